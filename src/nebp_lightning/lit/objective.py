"""The objective of NEBP+ training: the loss terms of one class and frame and their weighted sum over a window.

L_A on f_rho of the scored pairs and L_F on f_omega (paper Sec. III-D, `nn/losses.py`), NEBP's L_R on the
association marginals after the enhancement, and L_C of the clutter network (nn/clutter.py).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import torch

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.data.labels import association_targets, false_alarm_targets
from nebp_lightning.nn.base import EnhancementNetworks
from nebp_lightning.nn.clutter import ClutterNetwork, reference_points
from nebp_lightning.nn.features import class_indices, point_cross_proximity, point_proximity
from nebp_lightning.nn.losses import affinity_loss, association_loss, clutter_loss, false_alarm_loss

# model.loss: the keys the module reads and their defaults (the config check takes its keys from here)
LOSS_DEFAULTS = {"u": 0.5, "affinity_weight": 1.0, "false_alarm_weight": 1.0, "clutter_reference_points": 64,
                 "association_weight": 1.0, "missed_weight": 0.01}


def frame_losses(networks: EnhancementNetworks, record, po_instance: torch.Tensor, loss_cfg: Mapping[str, float],
                 num_iterations: int) -> dict[str, torch.Tensor]:
    """L_A (L_A1, L_A2), NEBP's L_R and L_F (L_F1, L_F2) of one class and frame: `record` the hook's record of
    the step, po_instance the labels of its legacy POs, num_iterations the class's data-association iterations."""
    ctx, out = record.context, record.out
    meas_instance = ctx.detections.gt_instance
    if meas_instance is None:
        raise ValueError("training needs labelled detections (a split with annotations): "
                         f"class {record.class_name} has gt_instance None")
    terms = {}
    scored = ctx.pair_mask if networks.affinity_pairs == "gated" else torch.ones_like(ctx.pair_mask)
    if networks.use_affinity and bool(scored.any()):
        target = association_targets(po_instance, meas_instance, dtype=out.f_rho.dtype)
        terms["L_A"], terms["L_A1"], terms["L_A2"] = affinity_loss(out.f_rho[scored], target[scored])
    weight = float(loss_cfg["association_weight"])
    if out.f_rho_missed is not None and weight > 0 and len(ctx.legacy) and len(ctx.detections):
        # NEBP corrects beta_i(0) too: trained, with the whole row, through the association marginals
        p_legacy, _ = association_marginals(out.beta_enh, out.xi_enh, num_iterations)
        target = association_targets(po_instance, meas_instance, dtype=p_legacy.dtype)
        terms["L_R"] = association_loss(p_legacy, target, ctx.pair_mask, float(loss_cfg["missed_weight"]))
    if networks.use_false_alarm and len(ctx.detections):
        target = false_alarm_targets(meas_instance, dtype=out.f_omega.dtype)
        terms["L_F"], terms["L_F1"], terms["L_F2"] = false_alarm_loss(
            out.f_omega, target, float(loss_cfg["u"]), logit=out.f_omega_logit)
    return terms


def clutter_frame_loss(clutter: ClutterNetwork, record, frame, reference_count: int,
                       half_width: float) -> torch.Tensor | None:
    """L_C of one class and frame (nn/clutter.py): the class's false alarms against `reference_count` points
    drawn from BP's clutter density f_FA (the ROI square of `half_width` around the ego vehicle), both placed
    against the class's predicted legacy POs; None without false alarms."""
    ctx = record.context
    false_alarm = ctx.detections.gt_instance < 0
    if not bool(false_alarm.any()):
        return None
    z = ctx.detections.z[:, :2]
    try:
        reference = reference_points(frame.ego_xy, half_width, reference_count, z.dtype, z.device)
    except ValueError as error:
        raise ValueError(f"model.networks.clutter: sample {frame.sample_token}: {error}") from None
    points = torch.cat([z[false_alarm], reference])
    proximity = point_proximity(points, ctx.predicted_estimate[:, :2], ctx.legacy.existence)
    point_class = class_indices(record.class_name, len(points), z.device)
    if clutter.use_cross:  # a per-class step has no frame_pos: its hook already raised
        xy, existence, po_class = record.frame_pos
        proximity = torch.cat([proximity, point_cross_proximity(points, point_class, xy, existence, po_class)],
                              dim=1)
    logit = clutter.logit(proximity, point_class)
    count = int(false_alarm.sum())
    return clutter_loss(logit[:count], logit[count:])


def total_loss(means: Mapping[str, torch.Tensor], loss_cfg: Mapping[str, float],
               parameters: Iterable[torch.nn.Parameter]) -> torch.Tensor:
    """The loss of a window from the means of its terms over (class, frame): the weighted L_A, L_F, L_R and L_C."""
    # A zero-valued term on every parameter keeps the graph (and DDP's reducer) whole on empty windows.
    total = sum(0.0 * p.sum() for p in parameters)
    return total + float(loss_cfg["affinity_weight"]) * means.get("L_A", 0.0) \
        + float(loss_cfg["false_alarm_weight"]) * means.get("L_F", 0.0) + means.get("L_C", 0.0) \
        + float(loss_cfg["association_weight"]) * means.get("L_R", 0.0)
