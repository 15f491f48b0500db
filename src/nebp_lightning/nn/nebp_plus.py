"""All NEBP+ networks, built from their components (paper Fig. 2, Table II)."""

from __future__ import annotations

from functools import partial
from typing import Callable

import torch
from torch import nn

from nebp_lightning.nn.affinity import SIMILARITIES, AffinityNetwork
from nebp_lightning.nn.base import (EnhancementNetworks, Enhanced, build_encoder, check_messages, feature_dims,
                                    last_linear, scored_pairs)
from nebp_lightning.nn.clutter import ClutterNetwork
from nebp_lightning.nn.encoder import BevEncoder, BevInputs
from nebp_lightning.nn.enhancement import enhance_messages, normalise_beta
from nebp_lightning.nn.false_alarm import PAPER_INPUTS, FalseAlarmNetwork
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, legacy_cross_proximity, legacy_proximity

__all__ = ["TABLE_II_ROWS", "Enhanced", "NebpPlusNetworks"]

# Each ablation row of the paper's Table II: the affinity network's features (None: no affinity coefficient) and
# whether it has the false-alarm network (the NEBP row is the predecessor method, nn/nebp.py).
TABLE_II_ROWS: dict[str, dict] = {
    "bp": dict(affinity=None, false_alarm=False),
    "affinity_motion_bp": dict(affinity=("motion", "bp"), false_alarm=False),
    "affinity_shape_bp": dict(affinity=("shape", "heat", "bp"), false_alarm=False),
    "affinity_only": dict(affinity=SIMILARITIES, false_alarm=False),
    "false_alarm_only": dict(affinity=None, false_alarm=True),
    "nebp_plus": dict(affinity=SIMILARITIES, false_alarm=True),
}


class NebpPlusNetworks(EnhancementNetworks):
    """The BEV encoder, the affinity network and the false-alarm rejection network of one NEBP+ model.

    Each argument is a component's factory (a class, or a `functools.partial` of one as a `_partial_: true`
    config gives), None switching it off: encoder (`BevEncoder`, D of eqs. D1, D2), affinity
    (`AffinityNetwork`, f_rho), false_alarm (`FalseAlarmNetwork`, f_omega) and clutter (`ClutterNetwork`, not
    in the paper: D_Clu's estimate of how much denser the false alarms lie where a measurement is than BP's
    uniform clutter density scales the measurement's messages on both sides; trained by L_C, works with either
    coefficient or none). They are built in this order, the encoder only when a network reads it; the
    affinity and false-alarm networks read the encoder's features (their `features` / `inputs`).
    bev, u (keywords, at run time): the data's BEV inputs (without BEV maps, shape and heat are switched off
    with a warning) and the weight u of L_F2 (the false-alarm network's likelihood-ratio form reads it).
    Coefficients are computed in the networks' dtype (float32 by default) and returned in beta's dtype.

    As the enhancement hook of `ClassTracker.step` (a `StepContext` in, (beta, xi) out):
        po = nets.po_features(ctx.predicted_estimate[:, :4], ctx.legacy.birth_box, *po_patches, class_name=name)
        out = nets(ctx.messages.beta, ctx.xi, po,
                   nets.measurement_features(ctx.detections, *meas_patches, class_name=name), ctx.pair_mask)
        return out.beta_enh, out.xi_enh
    and the losses take out.f_rho[ctx.pair_mask] and out.f_omega with out.f_omega_logit.
    """

    all_classes_at_once = True  # per pair (affinity) and per measurement (D_Far, with its class as an input)

    def __init__(self, encoder: Callable[..., BevEncoder] | None = BevEncoder,
                 affinity: Callable[..., AffinityNetwork] | None = AffinityNetwork,
                 false_alarm: Callable[..., FalseAlarmNetwork] | None = FalseAlarmNetwork,
                 clutter: Callable[..., ClutterNetwork] | None = None, *, bev: BevInputs = BevInputs(),
                 u: float = 0.5):
        super().__init__()
        self.encoder = build_encoder(encoder, bev, affinity is not None or false_alarm is not None, "NEBP+")
        dims = feature_dims(self.encoder)
        self.affinity = affinity(dims=dims, bev=bev) if affinity is not None else None
        self.false_alarm = false_alarm(dims=dims, bev=bev, u=u) if false_alarm is not None else None
        self.clutter = clutter() if clutter is not None else None
        self.use_affinity, self.use_false_alarm = self.affinity is not None, self.false_alarm is not None
        self.affinity_pairs = self.affinity.pairs if self.affinity is not None else "gated"

    @classmethod
    def from_table_row(cls, row: str, encoder: Callable[..., BevEncoder] | None = BevEncoder,
                       affinity: Callable[..., AffinityNetwork] = AffinityNetwork,
                       false_alarm: Callable[..., FalseAlarmNetwork] = FalseAlarmNetwork,
                       **kwargs) -> "NebpPlusNetworks":
        """The networks of one Table II row (a key of TABLE_II_ROWS) from the factories of its components (their
        sizes; the row sets the affinity features, and the false-alarm network reads the paper's inputs)."""
        if row not in TABLE_II_ROWS:
            raise KeyError(f"unknown Table II row {row!r}; known: {sorted(TABLE_II_ROWS)}")
        features, with_false_alarm = TABLE_II_ROWS[row]["affinity"], TABLE_II_ROWS[row]["false_alarm"]
        reads = set(features or ()) | set(PAPER_INPUTS if with_false_alarm else ())
        return cls(encoder=encoder if reads & {"shape", "heat"} else None,
                   affinity=partial(affinity, features=features) if features is not None else None,
                   false_alarm=partial(false_alarm, inputs=PAPER_INPUTS) if with_false_alarm else None, **kwargs)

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
            f_omega = torch.sigmoid(logit.to(beta.dtype))
            weight = self.false_alarm.message_weight(logit.to(beta.dtype), f_omega)
        if self.clutter is not None:
            proximity = legacy_proximity(po, meas)
            if self.clutter.use_cross:
                proximity = torch.cat([proximity, legacy_cross_proximity(po, meas)], dim=1)
            weight = weight * self.clutter.weight(proximity, meas.class_index).to(beta.dtype)
        beta_enh, xi_enh = enhance_messages(beta, xi, f_rho, weight, pair_mask)
        return Enhanced(beta_enh, xi_enh, f_rho, f_omega, logit)

    def init_near_bp(self, affinity_bias: float, false_alarm_bias: float) -> None:
        """As EnhancementNetworks.init_near_bp; the likelihood-ratio form starts at LR = 1 (plain BP) whatever
        false_alarm_bias says (`FalseAlarmNetwork.near_bp_bias`), since that bias is meant for the coefficient."""
        if self.false_alarm is not None:
            false_alarm_bias = self.false_alarm.near_bp_bias(false_alarm_bias)
        super().init_near_bp(affinity_bias, false_alarm_bias)

    def output_layers(self) -> tuple[nn.Linear | None, nn.Linear | None]:
        return (last_linear(self.affinity.affinity_net) if self.affinity is not None else None,
                last_linear(self.false_alarm.net) if self.false_alarm is not None else None)

    def fusion_weights(self) -> dict[str, float]:
        """Mean learned weight omega per similarity over the pairs of the last call, for logging."""
        return self.affinity.mean_weights() if self.affinity is not None else {}
