"""All NEBP+ networks behind one feature-subset configuration (paper Fig. 2, Table II)."""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch
from torch import nn

from nebp_lightning.nn.affinity import AffinityNetwork
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import EnhancementNetworks, Enhanced, bev_switches, check_messages, last_linear
from nebp_lightning.nn.clutter import ClutterNetwork
from nebp_lightning.nn.enhancement import (FALSE_ALARM_FORMS, enhance_messages, false_alarm_likelihood_ratio,
                                          normalise_beta)
from nebp_lightning.nn.false_alarm import FalseAlarmNetwork
from nebp_lightning.nn.features import (MeasurementFeatures, PoFeatures, legacy_claim, legacy_cross_proximity,
                                         legacy_proximity)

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


def detached_bev(features):
    """The same PoFeatures / MeasurementFeatures with the BEV encoder's outputs (shape, heat) detached."""
    return dataclasses.replace(features, **{name: getattr(features, name).detach() for name in ("shape", "heat")
                                            if getattr(features, name) is not None})


class NebpPlusNetworks(EnhancementNetworks):
    """The BEV encoder, the affinity network and the false-alarm rejection network of one NEBP+ model.

    use_affinity / use_false_alarm switch the two coefficients; use_motion, use_box, use_shape, use_heat,
    use_bp select the features (motion and BP enter the affinity network only; box, shape and heat both);
    use_score, use_class, use_range, use_speed, use_support, use_cross_support, use_proximity add inputs of D_Far
    that are not in the paper (see FalseAlarmNetwork; use_proximity needs PoFeatures.existence);
    false_alarm_shape=False (not in the paper) keeps the shape feature out of D_Far and in the affinity network
    only: a shape signature identifies an object, so a per-measurement classifier fed with it can learn the
    training split's objects (on the embedded data its held-out AUC is lower with shape, its held-out AMOTA
    higher: README, "Results on the embedded data").
    false_alarm_form: "coefficient" (the paper: f_omega scales the messages) or "likelihood_ratio" (not in
    the paper: LR = false_alarm_u f_omega / (1 - f_omega) does, see nn/enhancement.py); false_alarm_u is
    the loss weight u that D_Far is trained with.
    affinity_trains_encoder=False (not in the paper): L_A does not reach the shared BEV encoder (the affinity
    network reads the shape and heat features detached), so only L_F trains it; with it on, the affinity
    loss, large while f_rho is still near 0, moves the heat features D_Far relies on.
    encoder_statistics=True (not in the paper) gives the encoder's MLP each patch channel's max and mean
    (see PatchEncoder).
    heat_class_aligned=True (not in the paper) reorders every heat patch's channel groups so that the group of
    the patch's class comes first (`data.bev.class_aligned_heat`): the encoder reads the evidence for the
    class a box claims at the same channels for every class (the BEV format's layout of 4 channels per class).
    birth_false_alarm=True (not in the paper; needs the likelihood-ratio form) adds a second network of D_Far's
    inputs whose likelihood ratio scales the new-PO side (nn/enhancement.py; trained by `birth_targets`).
    false_alarm_max_ratio=c (not in the paper; likelihood-ratio form only) caps both ratios at c: with c = 1 the
    networks only weaken measurements, as the paper's f_omega does (nn/enhancement.py, "A capped ratio").
    affinity_attenuation=True (not in the paper) lets f_rho < 0 scale its pair's message by e^{f_rho}
    (nn/enhancement.py): the paper's relu keeps only the boost; affinity_existence=True (not in the paper) gives
    the affinity network the PO's existence beside the motion difference (AffinityNetwork, use_existence).
    clutter_intensity=True (not in the paper) adds D_Clu (nn/clutter.py), whose estimate of how much denser the
    false alarms lie where a measurement is than BP's uniform clutter density scales the measurement's messages
    on both sides (trained by L_C; works with either coefficient or none).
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
                 negative_slope: float = 0.01, use_class: bool = False, use_range: bool = False,
                 range_scale: float = 54.0, false_alarm_form: str = "coefficient", false_alarm_u: float = 0.5,
                 false_alarm_shape: bool = True, encoder_statistics: bool = False, use_speed: bool = False,
                 speed_scale: float = 10.0, affinity_trains_encoder: bool = True, heat_class_aligned: bool = False,
                 use_support: bool = False, use_cross_support: bool = False, birth_false_alarm: bool = False,
                 false_alarm_max_ratio: float | None = None, use_proximity: bool = False,
                 affinity_attenuation: bool = False, affinity_existence: bool = False,
                 clutter_intensity: bool = False, clutter_hidden: Sequence[int] = (32, 32),
                 clutter_claim: bool = False, clutter_cross: bool = False):
        super().__init__()
        if false_alarm_form not in FALSE_ALARM_FORMS:
            raise ConfigError(f"model.networks.false_alarm_form must be one of {list(FALSE_ALARM_FORMS)}, got "
                              f"{false_alarm_form!r}")
        if false_alarm_form == "likelihood_ratio" and not 0.0 < float(false_alarm_u) <= 1.0:
            raise ConfigError(f"model.networks.false_alarm_form=likelihood_ratio needs model.loss.u in (0, 1], got "
                              f"{false_alarm_u!r}")
        self.false_alarm_form, self.false_alarm_u = false_alarm_form, float(false_alarm_u)
        if false_alarm_max_ratio is not None:
            if false_alarm_form != "likelihood_ratio" or not use_false_alarm:
                raise ConfigError("model.networks.false_alarm_max_ratio caps the likelihood ratio: it needs "
                                  "use_false_alarm=true and false_alarm_form=likelihood_ratio (or set it to null)")
            if isinstance(false_alarm_max_ratio, bool) or not (isinstance(false_alarm_max_ratio, (int, float))
                                                                and 0.0 < false_alarm_max_ratio < math.inf):
                raise ConfigError(f"model.networks.false_alarm_max_ratio must be a positive number or null, got "
                                  f"{false_alarm_max_ratio!r}")
        self.false_alarm_max_ratio = None if false_alarm_max_ratio is None else float(false_alarm_max_ratio)
        self.affinity_trains_encoder = bool(affinity_trains_encoder)
        use_shape, use_heat = bev_switches(bev_available, use_shape, use_heat, "NEBP+")
        self.use_affinity, self.use_false_alarm = bool(use_affinity), bool(use_false_alarm)
        on = self.use_affinity or self.use_false_alarm
        self._build_encoder(use_shape and on, use_heat and on, shape_channels, heat_channels, patch_size, shape_dim,
                            heat_dim, encoder_conv_channels, encoder_hidden, negative_slope, encoder_statistics,
                            heat_class_aligned)
        if affinity_attenuation and not use_affinity:
            raise ConfigError("model.networks.affinity_attenuation=true needs use_affinity=true (it is the affinity "
                              "coefficient's negative part)")
        self.affinity_attenuation = bool(affinity_attenuation)
        self.affinity = (AffinityNetwork(use_motion, use_box, self.use_shape, self.use_heat, use_bp, shape_dim,
                                         heat_dim, similarity_hidden, weight_hidden, affinity_hidden, motion_scale,
                                         box_scale, negative_slope, affinity_existence) if use_affinity else None)
        if birth_false_alarm and not (use_false_alarm and false_alarm_form == "likelihood_ratio"):
            raise ConfigError("model.networks.birth_false_alarm=true needs use_false_alarm=true and "
                              "false_alarm_form=likelihood_ratio")
        make_false_alarm = lambda: FalseAlarmNetwork(  # noqa: E731
            use_box, self.use_shape and bool(false_alarm_shape), self.use_heat, use_score, shape_dim, heat_dim,
            false_alarm_hidden, box_scale, negative_slope, use_class, use_range, range_scale, use_speed, speed_scale,
            use_support, use_cross_support, use_proximity)
        self.use_proximity = bool(use_proximity) and bool(use_false_alarm)
        self.false_alarm = make_false_alarm() if use_false_alarm else None
        for name, on in (("clutter_claim", clutter_claim), ("clutter_cross", clutter_cross)):
            if on and not clutter_intensity:
                raise ConfigError(f"model.networks.{name}=true is an input of the clutter network and needs "
                                  f"model.networks.clutter_intensity=true")
        self.clutter = (ClutterNetwork(clutter_hidden, negative_slope, clutter_claim, clutter_cross)
                        if clutter_intensity else None)
        self.birth_false_alarm = make_false_alarm() if birth_false_alarm else None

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
            pair_index = pair_mask.nonzero()
            beta_hat_pairs = normalise_beta(beta)[:, 1:][pair_mask]
            po_in, meas_in = (po, meas) if self.affinity_trains_encoder else (detached_bev(po), detached_bev(meas))
            values = self.affinity(po_in, meas_in, beta_hat_pairs, pair_index).to(beta.dtype)
            f_rho = f_rho.index_put((pair_index[:, 0], pair_index[:, 1]), values)
        if self.use_proximity:
            meas = dataclasses.replace(meas, proximity=legacy_proximity(po, meas))
        f_omega, logit = beta.new_ones(num_meas), None
        weight = f_omega
        if self.false_alarm is not None:
            logit = self.false_alarm.logit(meas)
            f_omega = weight = torch.sigmoid(logit.to(beta.dtype))
            if self.false_alarm_form == "likelihood_ratio":
                weight = false_alarm_likelihood_ratio(logit.to(beta.dtype), self.false_alarm_u,
                                                      self.false_alarm_max_ratio)
        birth_logit = weight_new = None
        if self.birth_false_alarm is not None:
            birth_logit = self.birth_false_alarm.logit(meas)
            weight_new = false_alarm_likelihood_ratio(birth_logit.to(beta.dtype), self.false_alarm_u,
                                                      self.false_alarm_max_ratio)
        if self.clutter is not None:
            proximity = meas.proximity if meas.proximity is not None else legacy_proximity(po, meas)
            if self.clutter.use_claim:
                proximity = torch.cat([proximity, legacy_claim(po, meas)], dim=1)
            if self.clutter.use_cross:
                proximity = torch.cat([proximity, legacy_cross_proximity(po, meas)], dim=1)
            clutter = self.clutter.weight(proximity, meas.class_index).to(beta.dtype)
            weight_new = (weight if weight_new is None else weight_new) * clutter
            weight = weight * clutter
        beta_enh, xi_enh = enhance_messages(beta, xi, f_rho, weight, pair_mask, weight_new, self.affinity_attenuation)
        return Enhanced(beta_enh, xi_enh, f_rho, f_omega, logit, birth_logit)

    def init_near_bp(self, affinity_bias: float, false_alarm_bias: float) -> None:
        """As EnhancementNetworks.init_near_bp; the likelihood-ratio form starts at LR = u e^bias = 1 (plain
        BP) whatever false_alarm_bias says, since that bias is meant for the coefficient form; with
        affinity_attenuation the affinity starts at f_rho = 0 (plain BP) whatever affinity_bias says."""
        if self.false_alarm_form == "likelihood_ratio":
            false_alarm_bias = -math.log(self.false_alarm_u)
        if self.affinity_attenuation:  # f_rho = 0 is plain BP; a negative bias would attenuate every pair
            affinity_bias = 0.0
        super().init_near_bp(affinity_bias, false_alarm_bias)
        if self.birth_false_alarm is not None:
            nn.init.constant_(last_linear(self.birth_false_alarm.net).bias, false_alarm_bias)

    def output_layers(self) -> tuple[nn.Linear | None, nn.Linear | None]:
        return (last_linear(self.affinity.affinity_net) if self.affinity is not None else None,
                last_linear(self.false_alarm.net) if self.false_alarm is not None else None)

    def fusion_weights(self) -> dict[str, float]:
        """Mean learned weight omega per similarity over the pairs of the last call, for logging."""
        return self.affinity.mean_weights() if self.affinity is not None else {}
