"""The false-alarm rejection network D_Far (paper Sec. III-B-3)."""

from __future__ import annotations

import math
from typing import Literal, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.affinity import DEFAULT_DIMS
from nebp_lightning.nn.base import provided
from nebp_lightning.nn.encoder import BevInputs
from nebp_lightning.nn.enhancement import FALSE_ALARM_FORMS, false_alarm_likelihood_ratio
from nebp_lightning.nn.features import MeasurementFeatures, feature_scale
from nebp_lightning.nn.mlp import mlp

INPUTS = ("box", "shape", "heat", "score", "class")  # D_Far's inputs in order
PAPER_INPUTS = ("box", "shape", "heat")  # eq. (f_omega): D_Far(B_j, S_j, H_j)
_FIELDS = {"class": "class_index"}  # the MeasurementFeatures field of an input named otherwise


class FalseAlarmNetwork(nn.Module):
    """f_omega^j = D_Far(B_j, S_j, H_j) in (0, 1), an MLP with a sigmoid output.

    inputs: the measurement's features D_Far reads, of box (divided by box_scale), shape, heat (the paper's),
    and, not in the paper, the inputs a detector file carries beside the box: score, the detection score, and
    class, the one-hot detection class (one network serves every class, and which heat channel group should
    respond depends on the class the detection claims).
    form: how f_omega enters the messages, "coefficient" (the paper: f_omega scales them) or
    "likelihood_ratio" (not in the paper: LR = u f_omega / (1 - f_omega), see nn/enhancement.py).
    dims, bev, u (keywords, from the networks at run time): the features' widths, whether the data has BEV maps
    (without them shape and heat are left out), and the weight u of L_F2 that D_Far is trained with.
    """

    def __init__(self, inputs: Sequence[Literal["box", "shape", "heat", "score", "class"]] = PAPER_INPUTS,
                 hidden: Sequence[int] = (128, 64), box_scale: float | Sequence[float] = 1.0,
                 form: Literal["coefficient", "likelihood_ratio"] = "coefficient", negative_slope: float = 0.01, *,
                 dims: Mapping[str, int] = DEFAULT_DIMS, bev: BevInputs = BevInputs(), u: float = 0.5):
        super().__init__()
        if form not in FALSE_ALARM_FORMS:
            raise ConfigError(f"model.networks.false_alarm.form must be one of {list(FALSE_ALARM_FORMS)}, got "
                              f"{form!r}")
        if form == "likelihood_ratio" and not 0.0 < float(u) <= 1.0:
            raise ConfigError(f"model.networks.false_alarm.form=likelihood_ratio needs model.loss.u in (0, 1], got "
                              f"{u!r}")
        self.form, self.u = form, float(u)
        self.inputs = provided(inputs, INPUTS, dims, bev, "model.networks.false_alarm.inputs")
        if not self.inputs:
            raise ConfigError(f"model.networks.false_alarm.inputs: at least one of {list(INPUTS)}")
        widths = {**dims, "score": 1, "class": len(TRACKING_CLASSES)}
        self.dims = {name: int(widths[name]) for name in self.inputs}
        self.net = mlp(sum(self.dims.values()), hidden, 1, negative_slope)
        self.register_buffer("box_scale", feature_scale(box_scale, 3, "box_scale"), persistent=False)

    def logit(self, meas: MeasurementFeatures) -> torch.Tensor:
        """The pre-sigmoid output [J] (keep it for a numerically stable L_F)."""
        dtype = self.net[0].weight.dtype
        parts = []
        for name in self.inputs:
            field = _FIELDS.get(name, name)
            value = getattr(meas, field)
            if value is None:
                raise ValueError(f"FalseAlarmNetwork uses the {name} feature, but MeasurementFeatures.{field} is None")
            if name == "score":
                value = value.unsqueeze(1)
            elif name == "class":
                value = F.one_hot(value.long(), len(TRACKING_CLASSES))
            elif name == "box":
                value = value / self.box_scale.to(value.dtype)
            if value.shape[1] != self.dims[name]:
                raise ValueError(f"MeasurementFeatures.{field} has {value.shape[1]} columns, FalseAlarmNetwork "
                                 f"expects {self.dims[name]}")
            parts.append(value.to(dtype))
        return self.net(torch.cat(parts, dim=1)).squeeze(1)

    def forward(self, meas: MeasurementFeatures) -> torch.Tensor:
        return torch.sigmoid(self.logit(meas))

    def message_weight(self, logit: torch.Tensor, f_omega: torch.Tensor) -> torch.Tensor:
        """What scales measurement j's messages: f_omega itself, or in the likelihood-ratio form LR_j from the logit."""
        return false_alarm_likelihood_ratio(logit, self.u) if self.form == "likelihood_ratio" else f_omega

    def near_bp_bias(self, bias: float) -> float:
        """The output bias that starts close to plain BP: `bias` for the coefficient (f_omega ~ 1), and in the
        likelihood-ratio form -log u (LR = u e^bias = 1), whatever `bias` says."""
        return -math.log(self.u) if self.form == "likelihood_ratio" else bias
