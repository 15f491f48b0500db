"""In-memory frames: what every loader yields and what the trackers and networks consume.

All coordinates are global (nuScenes world frame), metres and metres per second.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class ClassDetections:
    """The detections of one tracking class in one frame (J of them; J may be 0).

    z: [J, 4] measurement (x, y, vx, vy); size: [J, 3] (width, length, height); height: [J] box centre z;
    yaw: [J] heading in radians; score: [J] detection score in (0, 1].
    is_true: [J] bool, training label (matched to an annotation), or None when no ground truth is known.
    gt_instance: [J] long, the matched annotation's instance index (-1 for false alarms), or None.
    """

    z: torch.Tensor
    size: torch.Tensor
    height: torch.Tensor
    yaw: torch.Tensor
    score: torch.Tensor
    is_true: torch.Tensor | None = None
    gt_instance: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.z.shape[0])

    def select(self, index: torch.Tensor) -> "ClassDetections":
        """The detections picked by a boolean mask or an index tensor, labels included."""
        if index.dtype == torch.bool:
            pick = lambda t: None if t is None else t[index]  # noqa: E731
        else:  # index_select: less overhead than advanced indexing on small tensors
            pick = lambda t: None if t is None else torch.index_select(t, 0, index)  # noqa: E731
        return ClassDetections(**{k: pick(v) for k, v in vars(self).items()})

    def roi_mask(self, ego_xy, half_width: float | torch.Tensor) -> torch.Tensor:
        """[J] bool: inside the square region of interest of half side half_width (a number or one per
        detection [J]) around ego_xy."""
        half = torch.as_tensor(half_width, dtype=self.z.dtype, device=self.z.device)
        ego = torch.as_tensor(ego_xy, dtype=self.z.dtype, device=self.z.device)
        return ((self.z[:, :2] - ego).abs() <= (half[:, None] if half.dim() else half)).all(1)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> "ClassDetections":
        """These detections on `device`, their floating-point fields in `dtype` (when given); self when
        nothing changes."""
        device = torch.device(device)
        if self.z.device == device and (dtype is None or self.z.dtype == dtype):
            return self
        move = lambda t: None if t is None else t.to(device, dtype if dtype is not None and t.is_floating_point()  # noqa: E731
                                                     else t.dtype)
        return ClassDetections(**{k: move(v) for k, v in vars(self).items()})

    @staticmethod
    def from_z(z: torch.Tensor) -> "ClassDetections":
        """Detections from measurements alone (unit boxes, zero height and yaw, score 1), on z's device."""
        num, kind = z.shape[0], dict(dtype=z.dtype, device=z.device)
        return ClassDetections(z=z, size=torch.ones(num, 3, **kind), height=torch.zeros(num, **kind),
                               yaw=torch.zeros(num, **kind), score=torch.ones(num, **kind))

    @staticmethod
    def empty(dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> "ClassDetections":
        kind = dict(dtype=dtype, device=device)
        return ClassDetections(z=torch.zeros(0, 4, **kind), size=torch.zeros(0, 3, **kind),
                               height=torch.zeros(0, **kind), yaw=torch.zeros(0, **kind),
                               score=torch.zeros(0, **kind))


@dataclass
class GroundTruthBox:
    """One annotation of one frame, for labels and plots (global frame)."""

    instance: int
    tracking_name: str
    xy: tuple[float, float]
    velocity: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float


@dataclass
class Frame:
    """One key frame (sample) of a scene: detections of every tracking class and the ego position.

    timestamp is in seconds; ego_xy is the ego vehicle's (x, y), the centre of the region of interest.
    ground_truth is the list of tracked annotations when the split has them (empty otherwise).
    """

    scene_token: str
    sample_token: str
    timestamp: float
    ego_xy: tuple[float, float]
    detections: dict[str, ClassDetections]
    ground_truth: list[GroundTruthBox] = field(default_factory=list)
