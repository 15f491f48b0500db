"""The false-alarm rejection network D_Far (paper Sec. III-B-3)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.features import MeasurementFeatures, feature_scale
from nebp_lightning.nn.mlp import mlp


_INPUTS = ("box", "shape", "heat", "score", "class_index")  # D_Far's inputs in order (MeasurementFeatures fields)


class FalseAlarmNetwork(nn.Module):
    """f_omega^j = D_Far(B_j, S_j, H_j) in (0, 1), an MLP with a sigmoid output.

    Inputs are the measurement's box (divided by box_scale), shape and heat features, each only when
    switched on. Not in the paper, default off, the inputs a detector file carries beside the box:
    use_score appends the detection score, use_class the one-hot detection class (one network serves
    every class, and which heat channel group should respond depends on the class the detection claims).
    """

    def __init__(self, use_box: bool = True, use_shape: bool = True, use_heat: bool = True, use_score: bool = False,
                 shape_dim: int = 64, heat_dim: int = 32, hidden: Sequence[int] = (128, 64),
                 box_scale: float | Sequence[float] = 1.0, negative_slope: float = 0.01, use_class: bool = False):
        super().__init__()
        switches = dict(box=use_box, shape=use_shape, heat=use_heat, score=use_score, class_index=use_class)
        self.inputs = tuple(name for name in _INPUTS if switches[name])
        if not self.inputs:
            raise ConfigError("FalseAlarmNetwork: at least one of use_box, use_shape, use_heat, use_score, use_class "
                              "must be on")
        widths = dict(box=3, shape=int(shape_dim), heat=int(heat_dim), score=1, class_index=len(TRACKING_CLASSES))
        self.dims = {name: d for name, d in widths.items() if name in self.inputs}
        self.net = mlp(sum(self.dims.values()), hidden, 1, negative_slope)
        self.register_buffer("box_scale", feature_scale(box_scale, 3, "box_scale"), persistent=False)

    def logit(self, meas: MeasurementFeatures) -> torch.Tensor:
        """The pre-sigmoid output [J] (keep it for a numerically stable L_F)."""
        dtype = self.net[0].weight.dtype
        parts = []
        for name in self.inputs:
            value = getattr(meas, name)
            if value is None:
                raise ValueError(f"FalseAlarmNetwork uses the {name} feature, but MeasurementFeatures.{name} is None")
            if name == "score":
                value = value.unsqueeze(1)
            elif name == "class_index":
                value = F.one_hot(value.long(), len(TRACKING_CLASSES))
            elif name == "box":
                value = value / self.box_scale.to(value.dtype)
            if value.shape[1] != self.dims[name]:
                raise ValueError(f"MeasurementFeatures.{name} has {value.shape[1]} columns, FalseAlarmNetwork "
                                 f"expects {self.dims[name]}")
            parts.append(value.to(dtype))
        return self.net(torch.cat(parts, dim=1)).squeeze(1)

    def forward(self, meas: MeasurementFeatures) -> torch.Tensor:
        return torch.sigmoid(self.logit(meas))
