"""The local clutter intensity (model.networks.clutter, not in the paper).

BP models the false alarms of a class as a Poisson process of mean mu_FA with density f_FA, uniform on the
ROI square (bp/messages.py). Measurement j enters the legacy messages through q(x, 1, a = j), proportional to
p_d f(z_j | x) / (mu_FA f_FA(z_j)), and the new-PO side through C_j = mu_u int f_u(x) f(z_j | x) dx /
(mu_FA f_FA(z_j)) (nn/enhancement.py). If the false alarms have the intensity mu_FA p_FA(z) instead, both
ratios change by the same factor
    m_j = f_FA(z_j) / p_FA(z_j),
which scales the messages as the false-alarm coefficient does (beta_enh_i(j) = m_j beta_hat_i(j),
xi_enh = 1 + m_j (xi - 1)).

The clutter network D_Clu estimates log p_FA / f_FA from where a point lies against the tracker's POs of its
class, y = (d_est, d_any, r_any) of `nn.features.point_proximity`, and its class. L_C (`nn.losses.clutter_loss`)
trains it with the class-balanced binary cross-entropy of the paper's L_F on the frame's false alarms (target 1)
against `reference_points` drawn from f_FA (target 0); each term normalised by its count, its logit converges
pointwise to log p_FA(y) / p_ref(y), p_ref the density of y under f_FA, which is log p_FA(z) / f_FA(z) where
p_FA depends on z through y. So m_j = exp(-logit_j). D_Clu is trained by L_C alone: m enters the messages
detached.

Why: the false alarms of a detector (detections the devkit's 2 m gate leaves unmatched: clutter, duplicates
and detections displaced from their object) lie far more densely than f_FA says close to an established PO
and at about f_FA's density far from every PO (`scripts/clutter_ratios.py` prints what a checkpoint learned;
docs/results.md, "What the clutter network learns").
A uniform clutter model makes BP prefer a detection metres from a PO's prediction to a miss.

With model.networks.clutter.cross (not in the paper) y also holds (d_cross, class) of
`nn.features.point_cross_proximity`: how far the nearest established PO of another class lies, and its class.
A detector that reports an object as another class puts a false alarm of that class on the object's PO, so
the false alarms of a class lie densely on the established POs of the classes it is confused with (a truck's
on cars, a bicycle's on pedestrians), which the class's own POs cannot show.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.enhancement import false_alarm_likelihood_ratio
from nebp_lightning.nn.features import CROSS_WIDTH, PROXIMITY_MAX_DISTANCE
from nebp_lightning.nn.mlp import mlp


class ClutterNetwork(nn.Module):
    """D_Clu: log p_FA(y) / p_ref(y) of a point from its proximity y [N, 3] (with cross the CROSS_WIDTH
    columns of `point_cross_proximity` appended) and its class (module doc).

    lr: the learning rate of its parameters (the rest train at model.optimizer.lr): its log ratios reach 5
    within a few hundred steps only at a rate of this order."""

    def __init__(self, hidden: Sequence[int] = (32, 32), cross: bool = False, lr: float = 1.0e-2,
                 negative_slope: float = 0.01):
        super().__init__()
        if not float(lr) > 0:
            raise ConfigError(f"model.networks.clutter.lr must be positive, got {lr!r}")
        self.use_cross, self.lr = bool(cross), float(lr)
        self.width = 3 + CROSS_WIDTH * self.use_cross
        self.net = mlp(self.width + len(TRACKING_CLASSES), hidden, 1, negative_slope)
        last = self.net[-1]
        nn.init.zeros_(last.weight)  # m = 1 at the start: BP's uniform clutter
        nn.init.zeros_(last.bias)

    def logit(self, proximity: torch.Tensor, class_index: torch.Tensor) -> torch.Tensor:
        """[N] from proximity [N, width] (d_est, d_any, r_any; with cross `nn.features.point_cross_proximity`
        appended) and class_index [N] (into TRACKING_CLASSES)."""
        if proximity.dim() != 2 or proximity.shape[1] != self.width:
            raise ValueError(f"ClutterNetwork: proximity must have shape [N, {self.width}], got "
                             f"{list(proximity.shape)}")
        if class_index is None or class_index.shape != proximity.shape[:1]:
            raise ValueError("ClutterNetwork needs the class index of every point (MeasurementFeatures.class_index), "
                             f"got {None if class_index is None else list(class_index.shape)} for "
                             f"{len(proximity)} points")
        dtype = self.net[0].weight.dtype
        scale = ([PROXIMITY_MAX_DISTANCE, PROXIMITY_MAX_DISTANCE, 1.0]
                 + ([PROXIMITY_MAX_DISTANCE] + [1.0] * (CROSS_WIDTH - 1)) * self.use_cross)
        scale = proximity.new_tensor(scale)
        inputs = torch.cat([proximity / scale, F.one_hot(class_index.long(), len(TRACKING_CLASSES))], dim=1)
        return self.net(inputs.to(dtype)).squeeze(1)

    def weight(self, proximity: torch.Tensor, class_index: torch.Tensor) -> torch.Tensor:
        """m = f_FA / p_FA = exp(-logit) [N], |logit| clamped as the false-alarm likelihood ratio's, detached
        (module doc)."""
        return false_alarm_likelihood_ratio(-self.logit(proximity, class_index).detach(), 1.0)


ESTABLISHED_EXISTENCE = 0.9  # the existence of the PO a point is placed against in `density_ratios`


def density_ratios(network: ClutterNetwork, distances: Sequence[float]) -> dict[str, dict[str, list[float]]]:
    """What D_Clu learned: p_FA / f_FA = exp(logit) at each of `distances` (m), per class of the point (outer
    key), from an established PO (existence ESTABLISHED_EXISTENCE) of its own class (inner key "own") and, with
    use_cross, from an established PO of each other class with no PO of its own class within
    PROXIMITY_MAX_DISTANCE (inner key: that class)."""
    d = torch.as_tensor(list(distances), dtype=torch.float64)
    cap = torch.full_like(d, PROXIMITY_MAX_DISTANCE)
    no_po = torch.stack([cap, cap, torch.zeros_like(d)], 1)
    own_po = torch.stack([d, d, torch.full_like(d, ESTABLISHED_EXISTENCE)], 1)

    def cross(other: str | None) -> list[torch.Tensor]:
        if not network.use_cross:
            return []
        one_hot = torch.zeros(len(d), CROSS_WIDTH - 1, dtype=torch.float64)
        if other is None:
            return [cap[:, None], one_hot]
        one_hot[:, TRACKING_CLASSES.index(other)] = 1.0
        return [d[:, None], one_hot]

    def ratio(name: str, proximity: torch.Tensor, other: str | None) -> list[float]:
        index = torch.full((len(d),), TRACKING_CLASSES.index(name))
        with torch.no_grad():
            return network.logit(torch.cat([proximity, *cross(other)], 1), index).double().exp().tolist()

    table = {}
    for name in TRACKING_CLASSES:
        table[name] = {"own": ratio(name, own_po, None)}
        if network.use_cross:
            table[name].update({other: ratio(name, no_po, other) for other in TRACKING_CLASSES if other != name})
    return table


def reference_points(ego_xy, half_width: float, count: int, dtype: torch.dtype = torch.float32,
                     device: torch.device | str = "cpu", generator: torch.Generator | None = None) -> torch.Tensor:
    """[count, 2] points drawn from f_FA: uniform on the ROI square of half side half_width around ego_xy."""
    if ego_xy is None:
        raise ValueError("the clutter network's reference points need the frame's ego position (Frame.ego_xy), "
                         "which this frame does not have")
    centre = torch.as_tensor(ego_xy, dtype=dtype, device=device).reshape(2)
    unit = torch.rand(int(count), 2, dtype=dtype, device=device if generator is None else generator.device,
                      generator=generator).to(device)
    return centre + (2.0 * unit - 1.0) * float(half_width)
