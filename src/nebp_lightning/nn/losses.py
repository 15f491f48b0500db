"""The class-balanced binary cross-entropy losses L_A and L_F (paper Sec. III-D); not in the paper, the clutter
loss L_C (nn/clutter.py) and NEBP's association loss L_R (nn/nebp.py)."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


class AffinityLoss(NamedTuple):
    total: torch.Tensor  # L_A = L_A1 + L_A2
    l_a1: torch.Tensor
    l_a2: torch.Tensor


class FalseAlarmLoss(NamedTuple):
    total: torch.Tensor  # L_F = L_F1 + L_F2
    l_f1: torch.Tensor
    l_f2: torch.Tensor  # already contains the factor u, as in the paper


def _targets(values: torch.Tensor, target: torch.Tensor, name: str) -> torch.Tensor:
    if target.shape != values.shape:
        raise ValueError(f"{name}: target must have the shape of the coefficients {list(values.shape)}, "
                         f"got {list(target.shape)}")
    target = target.to(values.dtype)
    if target.numel() and not bool(((target >= 0) & (target <= 1)).all()):
        raise ValueError(f"{name}: target values must lie in [0, 1] (1 = true association / true detection)")
    return target


def _balanced(log_p: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """-sum(weight * log_p) / sum(weight), and 0 (still on the autograd graph) when sum(weight) = 0."""
    count = weight.sum()
    return -(weight * log_p).sum() / torch.where(count > 0, count, torch.ones_like(count))


def affinity_loss(f_rho: torch.Tensor, target: torch.Tensor) -> AffinityLoss:
    """L_A = L_A1 + L_A2 (eqs. L_A1, L_A2) on the affinity coefficients of the scored pairs.

    f_rho: affinity coefficients (any shape; pass the pairs inside the gate, e.g. f_rho[pair_mask]),
    target: f_gt,rho of the same shape, 1 where PO i and measurement j carry the same identity.
    L_A1 = -sum(t log sigmoid(f)) / sum(t), L_A2 = -sum((1 - t) log(1 - sigmoid(f))) / sum(1 - t), with
    log(1 - sigmoid(f)) = logsigmoid(-f); a term without pairs of its class is 0.
    """
    target = _targets(f_rho, target, "affinity_loss")
    l_a1 = _balanced(F.logsigmoid(f_rho), target)
    l_a2 = _balanced(F.logsigmoid(-f_rho), 1.0 - target)
    return AffinityLoss(l_a1 + l_a2, l_a1, l_a2)


def false_alarm_loss(f_omega: torch.Tensor, target: torch.Tensor, u: float,
                     logit: torch.Tensor | None = None) -> FalseAlarmLoss:
    """L_F = L_F1 + L_F2 on the false-alarm rejection coefficients f_omega [J].

    target: f_gt,omega [J], 1 for a true detection, 0 for a false alarm. u in [0, 1] down-weights the
    false-alarm class: L_F1 = -sum(t log f) / sum(t), L_F2 = -u sum((1 - t) log(1 - f)) / sum(1 - t).
    logit: D_Far's pre-sigmoid output (`FalseAlarmNetwork.logit`); when given, the logarithms are taken as
    logsigmoid(+-logit), otherwise log f_omega and log(1 - f_omega) are clamped at log(1e-12).
    """
    if not 0.0 <= float(u) <= 1.0:
        raise ValueError(f"false_alarm_loss: u must lie in [0, 1], got {u!r}")
    target = _targets(f_omega, target, "false_alarm_loss")
    if logit is not None:
        if logit.shape != f_omega.shape:
            raise ValueError(f"false_alarm_loss: logit must have the shape of f_omega {list(f_omega.shape)}, "
                             f"got {list(logit.shape)}")
        log_true, log_false = F.logsigmoid(logit), F.logsigmoid(-logit)
        target = target.to(logit.dtype)
    else:
        log_true = torch.log(f_omega.clamp_min(1e-12))
        log_false = torch.log((1.0 - f_omega).clamp_min(1e-12))
    l_f1 = _balanced(log_true, target)
    l_f2 = float(u) * _balanced(log_false, 1.0 - target)
    return FalseAlarmLoss(l_f1 + l_f2, l_f1, l_f2)


def association_loss(p_legacy: torch.Tensor, target: torch.Tensor, pair_mask: torch.Tensor,
                     missed_weight: float = 0.01) -> torch.Tensor:
    """L_R, the association term of NEBP's reference loss, on the association marginals p_legacy [I, J+1] that BP
    gives after the enhancement:
        L_R = -(sum_{i, j true, gated} log p(a_i = j) + missed_weight sum_{i without a true measurement} log p(a_i = 0)) / I.
    target [I, J]: 1 where PO i and measurement j carry the same identity; pair_mask [I, J]: the gated pairs (a
    true pair outside the gate cannot be associated and is left out). 0 (on the graph) without POs."""
    if target.shape != pair_mask.shape or p_legacy.shape != (target.shape[0], target.shape[1] + 1):
        raise ValueError(f"association_loss: p_legacy {list(p_legacy.shape)}, target {list(target.shape)} and "
                         f"pair_mask {list(pair_mask.shape)} do not describe one [I, J] graph")
    target = target.to(p_legacy.dtype)
    log_p = torch.log(p_legacy.clamp_min(1e-12))
    matched = (target * pair_mask.to(target.dtype) * log_p[:, 1:]).sum()
    missed = ((target.sum(1) == 0).to(target.dtype) * log_p[:, 0]).sum()
    return -(matched + float(missed_weight) * missed) / max(p_legacy.shape[0], 1)


def clutter_loss(logit_false_alarms: torch.Tensor, logit_reference: torch.Tensor) -> torch.Tensor:
    """L_C = -mean log sigmoid(l_FA) - mean log(1 - sigmoid(l_ref)) (nn/clutter.py); a term without points is 0."""
    l_1 = _balanced(F.logsigmoid(logit_false_alarms), torch.ones_like(logit_false_alarms))
    l_0 = _balanced(F.logsigmoid(-logit_reference), torch.ones_like(logit_reference))
    return l_1 + l_0
