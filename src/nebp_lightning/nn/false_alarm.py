"""The false-alarm rejection network D_Far (paper Sec. III-B-3)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.support import SUPPORT_MAX_DISTANCE
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.features import PROXIMITY_MAX_DISTANCE, MeasurementFeatures, feature_scale
from nebp_lightning.nn.mlp import mlp


# D_Far's inputs in order, the MeasurementFeatures field of those not named like it, and the support's columns
_INPUTS = ("box", "shape", "heat", "score", "class_index", "ego_distance", "speed", "support", "cross_support",
           "proximity")
_FIELD = {"speed": "motion", "cross_support": "support"}
_SUPPORT_COLUMNS = {"support": slice(0, 2), "cross_support": slice(2, 4)}


class FalseAlarmNetwork(nn.Module):
    """f_omega^j = D_Far(B_j, S_j, H_j) in (0, 1), an MLP with a sigmoid output.

    Inputs are the measurement's box (divided by box_scale), shape and heat features, each only when
    switched on. Not in the paper, default off, the inputs a detector file carries beside the box:
    use_score appends the detection score, use_class the one-hot detection class (one network serves
    every class, and which heat channel group should respond depends on the class the detection claims),
    use_range the distance to the ego vehicle divided by range_scale (far detections have few points),
    use_speed the detection's speed |(vx, vy)| divided by speed_scale (a detector's velocity head is
    regressed from the object's points over sweeps; a false alarm's velocity is whatever the head returns),
    use_support the temporal support (d_j / SUPPORT_MAX_DISTANCE, s_j) of `data.support`: whether the previous
    frame had a box of the class where this one is now; use_cross_support the same against the previous frame's
    boxes of the other classes (a box of the wrong class continues an object's boxes of another class);
    use_proximity the legacy-PO proximity (d_est / PROXIMITY_MAX_DISTANCE, d_any / PROXIMITY_MAX_DISTANCE, r_any)
    of `nn.features.legacy_proximity`: how far the nearest established PO of the class predicts its object.
    """

    def __init__(self, use_box: bool = True, use_shape: bool = True, use_heat: bool = True, use_score: bool = False,
                 shape_dim: int = 64, heat_dim: int = 32, hidden: Sequence[int] = (128, 64),
                 box_scale: float | Sequence[float] = 1.0, negative_slope: float = 0.01, use_class: bool = False,
                 use_range: bool = False, range_scale: float = 54.0, use_speed: bool = False,
                 speed_scale: float = 10.0, use_support: bool = False, use_cross_support: bool = False,
                 use_proximity: bool = False):
        super().__init__()
        switches = dict(box=use_box, shape=use_shape, heat=use_heat, score=use_score, class_index=use_class,
                        ego_distance=use_range, speed=use_speed, support=use_support,
                        cross_support=use_cross_support, proximity=use_proximity)
        self.inputs = tuple(name for name in _INPUTS if switches[name])
        if not self.inputs:
            raise ConfigError("FalseAlarmNetwork: at least one of use_box, use_shape, use_heat, use_score, use_class, "
                              "use_range, use_speed, use_support, use_cross_support, use_proximity must be on")
        if not float(range_scale) > 0:
            raise ConfigError(f"FalseAlarmNetwork: range_scale must be positive, got {range_scale!r}")
        if not float(speed_scale) > 0:
            raise ConfigError(f"FalseAlarmNetwork: speed_scale must be positive, got {speed_scale!r}")
        self.range_scale, self.speed_scale = float(range_scale), float(speed_scale)
        widths = dict(box=3, shape=int(shape_dim), heat=int(heat_dim), score=1, class_index=len(TRACKING_CLASSES),
                      ego_distance=1, speed=1, support=2, cross_support=2, proximity=3)
        self.dims = {name: d for name, d in widths.items() if name in self.inputs}
        self.net = mlp(sum(self.dims.values()), hidden, 1, negative_slope)
        self.register_buffer("box_scale", feature_scale(box_scale, 3, "box_scale"), persistent=False)

    def logit(self, meas: MeasurementFeatures) -> torch.Tensor:
        """The pre-sigmoid output [J] (keep it for a numerically stable L_F)."""
        dtype = self.net[0].weight.dtype
        parts = []
        for name in self.inputs:
            field = _FIELD.get(name, name)
            value = getattr(meas, field)
            if value is None:
                raise ValueError(f"FalseAlarmNetwork uses the {name} feature, but MeasurementFeatures.{field} is None")
            if name == "speed":
                value = value[:, 2:4].norm(dim=1) / self.speed_scale
            if name in ("score", "speed"):
                value = value.unsqueeze(1)
            elif name == "class_index":
                value = F.one_hot(value.long(), len(TRACKING_CLASSES))
            elif name == "ego_distance":
                value = (value / self.range_scale).unsqueeze(1)
            elif name == "box":
                value = value / self.box_scale.to(value.dtype)
            elif name in _SUPPORT_COLUMNS:
                value = value[:, _SUPPORT_COLUMNS[name]] / value.new_tensor([SUPPORT_MAX_DISTANCE, 1.0])
            elif name == "proximity":
                value = value / value.new_tensor([PROXIMITY_MAX_DISTANCE, PROXIMITY_MAX_DISTANCE, 1.0])
            if value.shape[1] != self.dims[name]:
                raise ValueError(f"MeasurementFeatures.{name} has {value.shape[1]} columns, FalseAlarmNetwork "
                                 f"expects {self.dims[name]}")
            parts.append(value.to(dtype))
        return self.net(torch.cat(parts, dim=1)).squeeze(1)

    def forward(self, meas: MeasurementFeatures) -> torch.Tensor:
        return torch.sigmoid(self.logit(meas))
