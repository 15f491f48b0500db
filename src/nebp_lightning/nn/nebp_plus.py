"""All NEBP+ networks behind one feature-subset configuration (paper Fig. 2, Table II)."""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from nebp_lightning.nn.affinity import AffinityNetwork
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import (EnhancementNetworks, Enhanced, bev_switches, check_affinity_pairs, check_messages,
                                   last_linear, scored_pairs)
from nebp_lightning.nn.clutter import ClutterNetwork
from nebp_lightning.nn.enhancement import (FALSE_ALARM_FORMS, enhance_messages, false_alarm_likelihood_ratio,
                                          normalise_beta)
from nebp_lightning.nn.false_alarm import FalseAlarmNetwork
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, legacy_cross_proximity, legacy_proximity

__all__ = ["TABLE_II_ROWS", "Enhanced", "NebpPlusNetworks"]

_OFF = dict(use_motion=False, use_box=False, use_shape=False, use_heat=False, use_bp=False)
_ALL = dict(use_motion=True, use_box=True, use_shape=True, use_heat=True, use_bp=True)

# The switches of each ablation row of the paper's Table II (the NEBP row is the predecessor method).
TABLE_II_ROWS: dict[str, dict[str, bool]] = {
    "bp": dict(use_affinity=False, use_false_alarm=False, **_OFF),
    "affinity_motion_bp": dict(use_affinity=True, use_false_alarm=False,
                               **{**_OFF, "use_motion": True, "use_bp": True}),
    "affinity_shape_bp": dict(use_affinity=True, use_false_alarm=False,
                              **{**_OFF, "use_shape": True, "use_heat": True, "use_bp": True}),
    "affinity_only": dict(use_affinity=True, use_false_alarm=False, **_ALL),
    "false_alarm_only": dict(use_affinity=False, use_false_alarm=True, **_ALL),
    "nebp_plus": dict(use_affinity=True, use_false_alarm=True, **_ALL),
}


class NebpPlusNetworks(EnhancementNetworks):
    """The BEV encoder, the affinity network and the false-alarm rejection network of one NEBP+ model.

    use_affinity / use_false_alarm switch the two coefficients; use_motion, use_box, use_shape, use_heat,
    use_bp select the features (motion and BP enter the affinity network only; box, shape and heat both);
    use_score and use_class add inputs of D_Far that are not in the paper (see FalseAlarmNetwork).
    false_alarm_form: "coefficient" (the paper: f_omega scales the messages) or "likelihood_ratio" (not in
    the paper: LR = false_alarm_u f_omega / (1 - f_omega) does, see nn/enhancement.py); false_alarm_u is
    the loss weight u that D_Far is trained with.
    encoder_statistics=True (not in the paper) gives the encoder's MLP each patch channel's max and mean
    (see PatchEncoder).
    heat_class_aligned=True (not in the paper) reorders every heat patch's channel groups so that the group of
    the patch's class comes first (`data.bev.class_aligned_heat`): the encoder reads the evidence for the
    class a box claims at the same channels for every class (the BEV format's layout of 4 channels per class).
    clutter_intensity=True (not in the paper) adds D_Clu (nn/clutter.py), whose estimate of how much denser the
    false alarms lie where a measurement is than BP's uniform clutter density scales the measurement's messages
    on both sides (trained by L_C; works with either coefficient or none); clutter_cross=True (not in the
    paper) also gives it the POs of the other classes (`nn.features.legacy_cross_proximity`).
    affinity_pairs: "gated" (f_rho on the pairs inside the gate, L_A over them) or "all" (f_rho on every
    PO-measurement pair of a class and L_A over them, as the paper's sums of eqs. L_A1, L_A2 run over every
    i, j; relu(f_rho) still enhances the gated pairs only: outside the gate beta = 0 and the tracker has no
    likelihood to update a belief with).
    bev_available=False (a data set without BEV maps) switches shape and heat off with a warning.
    Coefficients are computed in the networks' dtype (float32 by default) and returned in beta's dtype.

    As the enhancement hook of `ClassTracker.step` (a `StepContext` in, (beta, xi) out):
        po = nets.po_features(ctx.predicted_estimate[:, :4], ctx.legacy.birth_box, *po_patches, class_name=name)
        out = nets(ctx.messages.beta, ctx.xi, po,
                   nets.measurement_features(ctx.detections, *meas_patches, class_name=name), ctx.pair_mask)
        return out.beta_enh, out.xi_enh
    and the losses take out.f_rho[ctx.pair_mask] and out.f_omega with out.f_omega_logit.
    """

    all_classes_at_once = True  # per pair (affinity) and per measurement (D_Far, with its class as an input)

    def __init__(self, use_affinity: bool = True, use_false_alarm: bool = True, use_motion: bool = True,
                 use_box: bool = True, use_shape: bool = True, use_heat: bool = True, use_bp: bool = True,
                 use_score: bool = False, bev_available: bool = True, shape_channels: int = 64,
                 heat_channels: int = 32, patch_size: int = 8, shape_dim: int = 64, heat_dim: int = 32,
                 encoder_conv_channels: Sequence[int] = (32, 32), encoder_hidden: Sequence[int] = (128,),
                 similarity_hidden: Sequence[int] = (64, 32), weight_hidden: Sequence[int] = (128, 64),
                 affinity_hidden: Sequence[int] = (16, 16), false_alarm_hidden: Sequence[int] = (128, 64),
                 motion_scale: float | Sequence[float] = 1.0, box_scale: float | Sequence[float] = 1.0,
                 negative_slope: float = 0.01, use_class: bool = False, false_alarm_form: str = "coefficient",
                 false_alarm_u: float = 0.5, encoder_statistics: bool = False, heat_class_aligned: bool = False,
                 clutter_intensity: bool = False, clutter_hidden: Sequence[int] = (32, 32),
                 clutter_cross: bool = False, affinity_pairs: str = "gated"):
        super().__init__()
        self.affinity_pairs = check_affinity_pairs(affinity_pairs)
        if false_alarm_form not in FALSE_ALARM_FORMS:
            raise ConfigError(f"model.networks.false_alarm_form must be one of {list(FALSE_ALARM_FORMS)}, got "
                              f"{false_alarm_form!r}")
        if false_alarm_form == "likelihood_ratio" and not 0.0 < float(false_alarm_u) <= 1.0:
            raise ConfigError(f"model.networks.false_alarm_form=likelihood_ratio needs model.loss.u in (0, 1], got "
                              f"{false_alarm_u!r}")
        self.false_alarm_form, self.false_alarm_u = false_alarm_form, float(false_alarm_u)
        use_shape, use_heat = bev_switches(bev_available, use_shape, use_heat, "NEBP+")
        self.use_affinity, self.use_false_alarm = bool(use_affinity), bool(use_false_alarm)
        on = self.use_affinity or self.use_false_alarm
        self._build_encoder(use_shape and on, use_heat and on, shape_channels, heat_channels, patch_size, shape_dim,
                            heat_dim, encoder_conv_channels, encoder_hidden, negative_slope, encoder_statistics,
                            heat_class_aligned)
        self.affinity = (AffinityNetwork(use_motion, use_box, self.use_shape, self.use_heat, use_bp, shape_dim,
                                         heat_dim, similarity_hidden, weight_hidden, affinity_hidden, motion_scale,
                                         box_scale, negative_slope) if use_affinity else None)
        self.false_alarm = (FalseAlarmNetwork(use_box, self.use_shape, self.use_heat, use_score, shape_dim, heat_dim,
                                              false_alarm_hidden, box_scale, negative_slope, use_class)
                            if use_false_alarm else None)
        if clutter_cross and not clutter_intensity:
            raise ConfigError("model.networks.clutter_cross=true is an input of the clutter network and needs "
                              "model.networks.clutter_intensity=true")
        self.clutter = ClutterNetwork(clutter_hidden, negative_slope, clutter_cross) if clutter_intensity else None

    @classmethod
    def from_table_row(cls, row: str, **kwargs) -> "NebpPlusNetworks":
        """The networks of one Table II row (a key of TABLE_II_ROWS); kwargs set sizes and the rest."""
        if row not in TABLE_II_ROWS:
            raise KeyError(f"unknown Table II row {row!r}; known: {sorted(TABLE_II_ROWS)}")
        return cls(**{**TABLE_II_ROWS[row], **kwargs})

    def forward(self, beta: torch.Tensor, xi: torch.Tensor, po: PoFeatures, meas: MeasurementFeatures,
                pair_mask: torch.Tensor | None = None) -> Enhanced:
        """Coefficients and enhanced messages of one class and frame (Sec. III-C).

        beta [I, J+1], xi [J] from the tracker; pair_mask [I, J] bool, the pairs inside the gate (default:
        the pairs with beta > 0). With both networks off, beta_enh is the row-normalised beta and
        xi_enh = xi, so the association marginals are unchanged.
        """
        pair_mask = check_messages(beta, po, meas, pair_mask)
        num_po, num_meas = beta.shape[0], beta.shape[1] - 1
        f_rho = beta.new_zeros(num_po, num_meas)
        if self.affinity is not None:
            pair_index = scored_pairs(self.affinity_pairs, pair_mask, po.class_index, meas.class_index).nonzero()
            beta_hat_pairs = normalise_beta(beta)[:, 1:][pair_index[:, 0], pair_index[:, 1]]
            values = self.affinity(po, meas, beta_hat_pairs, pair_index).to(beta.dtype)
            f_rho = f_rho.index_put((pair_index[:, 0], pair_index[:, 1]), values)
        f_omega, logit = beta.new_ones(num_meas), None
        weight = f_omega
        if self.false_alarm is not None:
            logit = self.false_alarm.logit(meas)
            f_omega = weight = torch.sigmoid(logit.to(beta.dtype))
            if self.false_alarm_form == "likelihood_ratio":
                weight = false_alarm_likelihood_ratio(logit.to(beta.dtype), self.false_alarm_u)
        if self.clutter is not None:
            proximity = legacy_proximity(po, meas)
            if self.clutter.use_cross:
                proximity = torch.cat([proximity, legacy_cross_proximity(po, meas)], dim=1)
            weight = weight * self.clutter.weight(proximity, meas.class_index).to(beta.dtype)
        beta_enh, xi_enh = enhance_messages(beta, xi, f_rho, weight, pair_mask)
        return Enhanced(beta_enh, xi_enh, f_rho, f_omega, logit)

    def init_near_bp(self, affinity_bias: float, false_alarm_bias: float) -> None:
        """As EnhancementNetworks.init_near_bp; the likelihood-ratio form starts at LR = u e^bias = 1 (plain
        BP) whatever false_alarm_bias says, since that bias is meant for the coefficient form."""
        if self.false_alarm_form == "likelihood_ratio":
            false_alarm_bias = -math.log(self.false_alarm_u)
        super().init_near_bp(affinity_bias, false_alarm_bias)

    def output_layers(self) -> tuple[nn.Linear | None, nn.Linear | None]:
        return (last_linear(self.affinity.affinity_net) if self.affinity is not None else None,
                last_linear(self.false_alarm.net) if self.false_alarm is not None else None)

    def fusion_weights(self) -> dict[str, float]:
        """Mean learned weight omega per similarity over the pairs of the last call, for logging."""
        return self.affinity.mean_weights() if self.affinity is not None else {}
