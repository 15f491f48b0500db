"""How well a coefficient separates its two classes: the ROC AUC of f_omega (true detection vs false alarm) and
of f_rho (true PO-measurement pair vs not), logged per validation epoch beside the devkit's metrics."""

from __future__ import annotations

import math

import torch


def roc_auc(score: torch.Tensor, target: torch.Tensor) -> float:
    """The area under the ROC curve of `score` [N] for the binary `target` [N] (1 positive, 0 negative).

    The Mann-Whitney statistic: the probability that a random positive scores above a random negative, ties
    counting one half (average ranks). NaN when one of the classes is empty.
    """
    score = torch.as_tensor(score).detach().reshape(-1).to("cpu", torch.float64)
    target = torch.as_tensor(target).detach().reshape(-1).to("cpu")
    if score.shape != target.shape:
        raise ValueError(f"roc_auc: score has {score.numel()} values, target {target.numel()}")
    positive = target > 0.5
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = torch.argsort(score)
    sorted_score = score[order]
    ranks = torch.empty_like(score)
    # Average ranks over ties: every member of a run of equal scores gets the mean rank of the run.
    _, inverse, counts = torch.unique_consecutive(sorted_score, return_inverse=True, return_counts=True)
    ends = torch.cumsum(counts, 0).to(torch.float64)
    mean_rank = ends - (counts.to(torch.float64) - 1) / 2
    ranks[order] = mean_rank[inverse]
    u = float(ranks[positive].sum()) - n_pos * (n_pos + 1) / 2
    return u / (n_pos * n_neg)
