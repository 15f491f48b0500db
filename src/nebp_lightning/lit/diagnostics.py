"""What validation says about the networks beside the devkit: the loss terms and how well each coefficient
separates its classes."""

from __future__ import annotations

from typing import Mapping

import torch

from nebp_lightning.data.labels import association_targets, false_alarm_targets
from nebp_lightning.eval.classification import roc_auc


class CoefficientDiagnostics:
    """What validation says about the networks beside the devkit: the loss terms (L_A, L_F, ...: means over
    the (class, frame) pairs, as in training) and how well each coefficient separates its classes, as ROC AUC:
    f_omega_auc (true detections vs false alarms), score_auc (the detection score on the same detections, the
    separation D_Far has to beat), f_rho_auc (true vs other gated PO-measurement pairs)."""

    def __init__(self) -> None:
        self.terms: dict[str, list[float]] = {}
        self.values: dict[str, list[torch.Tensor]] = {}
        self.targets: dict[str, list[torch.Tensor]] = {}

    def _add(self, key: str, value: torch.Tensor, target: torch.Tensor) -> None:
        self.values.setdefault(key, []).append(value.detach().float().cpu())
        self.targets.setdefault(key, []).append(target.detach().float().cpu())

    def add(self, record, po_instance: torch.Tensor, terms: Mapping[str, torch.Tensor], affinity: bool) -> None:
        for key, value in terms.items():
            self.terms.setdefault(key, []).append(float(value))
        ctx, out = record.context, record.out
        if not len(ctx.detections):
            return
        meas_instance = ctx.detections.gt_instance
        fa_target = false_alarm_targets(meas_instance)
        self._add("score_auc", ctx.detections.score, fa_target)
        if out.f_omega_logit is not None:
            self._add("f_omega_auc", out.f_omega_logit, fa_target)
        if affinity and bool(ctx.pair_mask.any()):
            self._add("f_rho_auc", out.f_rho[ctx.pair_mask], association_targets(po_instance, meas_instance)[ctx.pair_mask])

    def gathered(self, world_size: int) -> "CoefficientDiagnostics":
        """All processes' diagnostics in one (a DDP validation splits the scenes)."""
        if world_size <= 1 or not torch.distributed.is_initialized():
            return self
        parts = [None] * world_size
        torch.distributed.all_gather_object(parts, (self.terms, self.values, self.targets))
        merged = CoefficientDiagnostics()
        for terms, values, targets in parts:
            for mine, theirs in ((merged.terms, terms), (merged.values, values), (merged.targets, targets)):
                for key, items in theirs.items():
                    mine.setdefault(key, []).extend(items)
        return merged

    def summary(self) -> dict[str, float]:
        out = {key: sum(items) / len(items) for key, items in self.terms.items() if items}
        for key, values in self.values.items():
            out[key] = roc_auc(torch.cat(values), torch.cat(self.targets[key]))
        return out
