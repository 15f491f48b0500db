"""Per-PO and per-measurement feature containers (paper Sec. III-B-1).

Motion and box features stay in the tracker's dtype (float64, global coordinates); the networks take
differences first and cast afterwards, so that positions of hundreds of metres lose no precision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections


def feature_scale(value: float | Sequence[float], size: int, name: str) -> torch.Tensor:
    """A positive per-column divisor [size] for a low-dimensional feature, from one number or size numbers."""
    scale = torch.as_tensor(value, dtype=torch.float64).flatten()
    if scale.numel() == 1:
        scale = scale.expand(size).clone()
    if scale.numel() != size or not bool((scale > 0).all()):
        raise ValueError(f"{name} must be a positive number or {size} positive numbers, got {value!r}")
    return scale


def _check(container: object, name: str, columns: dict[str, int | None], optional: tuple[str, ...]) -> int:
    """Check that every tensor field is [N, width] with one N for all fields; return N.

    A width of 0 accepts any number of columns, None asks for a vector [N].
    """
    n = None
    for field, width in columns.items():
        value = getattr(container, field)
        if value is None:
            if field in optional:
                continue
            raise ValueError(f"{name}.{field} is required, got None")
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name}.{field} must be a torch.Tensor, got {type(value).__name__}")
        expected_dim = 1 if width is None else 2
        if value.dim() != expected_dim or (width is not None and width > 0 and value.shape[1] != width):
            want = "[N]" if width is None else f"[N, {width if width > 0 else 'D'}]"
            raise ValueError(f"{name}.{field} must have shape {want}, got {list(value.shape)}")
        if n is None:
            n = int(value.shape[0])
        elif value.shape[0] != n:
            raise ValueError(f"{name}.{field} has {value.shape[0]} rows, but {name}.motion has {n}")
    return int(n or 0)


def class_indices(class_name: str | None, count: int, device) -> torch.Tensor | None:
    """[count] long, the index of class_name in TRACKING_CLASSES (None without a class)."""
    if class_name is None:
        return None
    if class_name not in TRACKING_CLASSES:
        raise ValueError(f"unknown tracking class {class_name!r}; known: {list(TRACKING_CLASSES)}")
    return torch.full((count,), TRACKING_CLASSES.index(class_name), dtype=torch.long, device=device)


@dataclass
class PoFeatures:
    """Features of the I legacy POs of one class at time k.

    motion: [I, 4] MMSE estimate (x, y, vx, vy) of the predicted state (the paper's underline-M).
    box: [I, 3] (width, length, height) stored at the PO's birth from the measurement that initiated it.
    shape: [I, D_s] and heat: [I, D_h] from `BevEncoder` on the BEV patches of frame k-1 taken at the PO's
        estimate at k-1 (eq. D1); None when the data set has no BEV maps or the features are switched off.
    existence: [I] the predicted existence probability r (detached) and class_index: [I] long, the POs'
        class; needed only for the clutter network's inputs (`legacy_proximity`, `legacy_cross_proximity`).
    """

    motion: torch.Tensor
    box: torch.Tensor
    shape: torch.Tensor | None = None
    heat: torch.Tensor | None = None
    existence: torch.Tensor | None = None
    class_index: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self._n = _check(self, "PoFeatures", {"motion": 4, "box": 3, "shape": 0, "heat": 0, "existence": None,
                                              "class_index": None}, ("shape", "heat", "existence", "class_index"))

    def __len__(self) -> int:
        return self._n


@dataclass
class MeasurementFeatures:
    """Features of the J measurements of one class at time k.

    motion: [J, 4] the measurement z_j = (x, y, vx, vy) itself; box: [J, 3] (width, length, height) from
    the detector; shape: [J, D_s], heat: [J, D_h] from `BevEncoder` on patches of frame k at z_j (eq. D2)
    or None; score: [J] detection score; class_index: [J] long, the detection's class (index into
    TRACKING_CLASSES). The last two are inputs of `FalseAlarmNetwork` only when its inputs list score / class.
    """

    motion: torch.Tensor
    box: torch.Tensor
    shape: torch.Tensor | None = None
    heat: torch.Tensor | None = None
    score: torch.Tensor | None = None
    class_index: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self._n = _check(self, "MeasurementFeatures", {"motion": 4, "box": 3, "shape": 0, "heat": 0, "score": None,
                                                       "class_index": None}, ("shape", "heat", "score", "class_index"))

    def __len__(self) -> int:
        return self._n

    @classmethod
    def from_detections(cls, detections: ClassDetections, shape: torch.Tensor | None = None,
                        heat: torch.Tensor | None = None, class_name: str | None = None) -> "MeasurementFeatures":
        """The features of one class's detections; class_name fills class_index (None: left empty)."""
        z = detections.z
        return cls(motion=z, box=detections.size, shape=shape, heat=heat, score=detections.score,
                   class_index=class_indices(class_name, len(z), z.device))


PROXIMITY_MAX_DISTANCE = 10.0  # metres; further POs count as none (and the clutter network reads d / this)
PROXIMITY_EXISTENCE = 0.5  # a PO at least this likely to exist counts as established (the declaration threshold)


def nearest_within(distance: torch.Tensor, allowed: torch.Tensor, value: torch.Tensor,
                   cap: float = PROXIMITY_MAX_DISTANCE) -> torch.Tensor:
    """[N, 2] (d, v) from distances [N, P] to the items `allowed` [N, P] (bool) with values [P]: the distance to
    the nearest allowed item, capped at `cap`, and its value (0 when none lies within the cap)."""
    distance = torch.where(allowed, distance, torch.full_like(distance, math.inf))
    nearest_distance, nearest = distance.min(dim=1)
    within = nearest_distance <= cap
    nearest_value = torch.where(within, torch.index_select(value, 0, nearest), torch.zeros_like(nearest_distance))
    return torch.stack([nearest_distance.clamp(max=cap), nearest_value], 1)


def legacy_proximity(po: PoFeatures, meas: MeasurementFeatures) -> torch.Tensor:
    """[J, 3] (d_est, d_any, r_any) of each measurement against the legacy POs of its class (not in the paper).

    d_est: distance from z_j to the nearest predicted position of a PO with existence >= PROXIMITY_EXISTENCE,
    d_any: to the nearest PO of any existence, r_any: that PO's existence; distances capped at
    PROXIMITY_MAX_DISTANCE (also the value without such a PO, with r_any = 0): the clutter network's input
    (nn/clutter.py). Classes are compared when both sides carry class_index.
    """
    return point_proximity(meas.motion[:, :2], po.motion[:, :2], po.existence,
                           _same_class(po, meas, "legacy_proximity"))


def _same_class(po: PoFeatures, meas: MeasurementFeatures, caller: str) -> torch.Tensor | None:
    """[J, I] bool, measurement j and PO i of one class (None when either side lacks class_index); checks that
    the POs carry their existence, which `caller` needs."""
    if po.existence is None:
        raise ValueError(f"{caller} needs PoFeatures.existence")
    if po.class_index is None or meas.class_index is None:
        return None
    return meas.class_index[:, None] == po.class_index[None]


def point_proximity(z: torch.Tensor, x: torch.Tensor, existence: torch.Tensor,
                    same: torch.Tensor | None = None) -> torch.Tensor:
    """[N, 3] (d_est, d_any, r_any) of points z [N, 2] against POs predicted at x [I, 2] with existence [I]
    (`legacy_proximity`); same [N, I] bool: the POs each point is compared with (None: all). In z's dtype."""
    x = x.to(z.dtype)
    if not len(x) or not len(z):
        return z.new_tensor([PROXIMITY_MAX_DISTANCE, PROXIMITY_MAX_DISTANCE, 0.0]).expand(len(z), 3).clone()
    distance = (z[:, None] - x[None]).norm(dim=2)  # [N, I]
    if same is None:
        same = torch.ones_like(distance, dtype=torch.bool)
    existence = existence.detach().to(z.dtype)
    established = same & (existence[None] >= PROXIMITY_EXISTENCE)
    d_est = nearest_within(distance, established, existence, PROXIMITY_MAX_DISTANCE)[:, :1]
    return torch.cat([d_est, nearest_within(distance, same, existence, PROXIMITY_MAX_DISTANCE)], dim=1)


CROSS_WIDTH = 1 + len(TRACKING_CLASSES)  # d_cross and the one-hot class of that PO


def point_cross_proximity(z: torch.Tensor, z_class: torch.Tensor, x: torch.Tensor, existence: torch.Tensor,
                          x_class: torch.Tensor) -> torch.Tensor:
    """[N, CROSS_WIDTH] (d_cross, one-hot class) of points z [N, 2] of classes z_class [N] against POs predicted
    at x [I, 2] with existence [I] and classes x_class [I] (indices into TRACKING_CLASSES): the distance to the
    nearest established PO (existence >= PROXIMITY_EXISTENCE) of another class, capped at
    PROXIMITY_MAX_DISTANCE, and that PO's class (zeros without such a PO within the cap). In z's dtype (not in
    the paper).

    Why: a detector that reports an object as another class (a car as a truck) puts a false alarm of that
    class on the object's established PO of its own class, which the class's own POs do not show (what such
    boxes cost BP: docs/results.md, "Where the gap lies").
    """
    x = x.to(z.dtype)
    if not len(x) or not len(z):
        return torch.cat([z.new_full((len(z), 1), PROXIMITY_MAX_DISTANCE), z.new_zeros(len(z), CROSS_WIDTH - 1)], 1)
    distance = (z[:, None] - x[None]).norm(dim=2)  # [N, I]
    other = (z_class[:, None] != x_class[None]) & (existence.detach()[None] >= PROXIMITY_EXISTENCE)
    nearest = nearest_within(distance, other, (x_class + 1).to(z.dtype), PROXIMITY_MAX_DISTANCE)  # class + 1, 0: none
    one_hot = torch.nn.functional.one_hot(nearest[:, 1].round().long(), CROSS_WIDTH)[:, 1:].to(z.dtype)
    return torch.cat([nearest[:, :1], one_hot], 1)


def legacy_cross_proximity(po: PoFeatures, meas: MeasurementFeatures) -> torch.Tensor:
    """[J, CROSS_WIDTH] `point_cross_proximity` of each measurement against the legacy POs of the other classes
    (not in the paper); both sides must carry class_index, as the step of all classes at once gives them."""
    if po.existence is None:
        raise ValueError("legacy_cross_proximity needs PoFeatures.existence")
    if po.class_index is None or meas.class_index is None:
        raise ValueError("legacy_cross_proximity compares a measurement with the POs of the other classes: it needs "
                         "the class_index of both (the tracker's step of all classes at once; a per-class step "
                         "sees one class only)")
    return point_cross_proximity(meas.motion[:, :2], meas.class_index, po.motion[:, :2], po.existence,
                                 po.class_index)
