"""The detection score in BP's measurement model (an extension beyond the paper; off reproduces it).

A detector reports with every measurement z_j a score s_j. Model it as a second measurement component,
independent of the kinematics given the origin: s_j ~ f_D(s) when an object generated it, s_j ~ f_FA,s(s)
when it is a false alarm (bp-mot.md, "Detection scores", as amplitude information enters BP in Meyer et al.,
Proc. IEEE 2018). The likelihood ratio of eq. (lik_legacy_PO) becomes

    q(x, 1, a = j; z) = p_d f(z_j | x) f_D(s_j) / (mu_FA f_FA(z_j) f_FA,s(s_j)),

and the new-PO factor of eq. (lik_new_PO) carries the same f_D(s_j) / f_FA,s(s_j), since a new object's
measurement is object-originated too. So with g_j = f_D(s_j) / f_FA,s(s_j):
    beta_i(j) <- g_j beta_i(j) for j >= 1 (eq. DA_beta; beta_i(0) is unchanged: a^i = 0 involves no score),
    xi_j - 1  <- g_j (xi_j - 1)            (eq. DA_xi; the b^j = i >= 1 part stays 1),
while the particle re-weighting l_ij^(p) / mean_p l_ij^(p) is unchanged (g_j does not depend on x). With
f_D = f_FA,s (g = 1) this is the paper's model.

The two densities are estimated per class from a labelled train split as histograms on K equal bins of
[0, 1] (`score_log_ratio`, data/estimate.py), after the input stage: log g(s) is the log ratio of the
smoothed bin frequencies of the true and of the false detections; both histograms are normalised over the
scores the stage lets through, so a score threshold is accounted for.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from nebp_lightning.bp.association import PairMatrix

SCORE_BINS = 10
LOG_RATIO_LIMIT = 6.0  # |log g| is clipped: a bin seen a few times should not veto or force an association


def score_log_ratio_table(true_scores: np.ndarray, false_scores: np.ndarray, bins: int = SCORE_BINS,
                          pseudo_count: float = 1.0) -> tuple[float, ...]:
    """log f_D - log f_FA,s on `bins` equal bins of [0, 1], from the scores of true and false detections:
    bin frequencies with `pseudo_count` added to every bin, clipped to +-LOG_RATIO_LIMIT."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    true_counts = np.histogram(np.clip(true_scores, 0.0, 1.0), edges)[0] + pseudo_count
    false_counts = np.histogram(np.clip(false_scores, 0.0, 1.0), edges)[0] + pseudo_count
    ratio = np.log(true_counts / true_counts.sum()) - np.log(false_counts / false_counts.sum())
    return tuple(float(v) for v in np.clip(ratio, -LOG_RATIO_LIMIT, LOG_RATIO_LIMIT))


def score_log_ratio(score: torch.Tensor, table: Sequence[float] | torch.Tensor) -> torch.Tensor:
    """log g_j [J] of scores [J] (in score's dtype and device) from one class's table; zeros for an empty table."""
    if len(table) == 0:
        return torch.zeros_like(score)
    table = torch.as_tensor(table, dtype=score.dtype, device=score.device)
    return table[_bin_index(score, len(table))]


def _bin_index(score: torch.Tensor, bins: int) -> torch.Tensor:
    """The bin of each score among `bins` equal bins of [0, 1] (1.0 in the last one)."""
    return (score * bins).floor().long().clamp_(0, bins - 1)


def apply_score_likelihood(beta: "torch.Tensor | PairMatrix", xi: torch.Tensor, log_g: torch.Tensor
                           ) -> tuple["torch.Tensor | PairMatrix", torch.Tensor]:
    """(beta, xi) with the score factor g_j (module docstring). beta [I, J+1] row-normalised in, row-normalised
    out (only ratios within a row matter; a `PairMatrix` stays one); xi [J]."""
    g = log_g.exp()
    xi = 1.0 + (xi - 1.0) * g
    if beta.shape[0] == 0 or beta.shape[1] <= 1:
        return beta, xi
    if isinstance(beta, PairMatrix):
        pairs = beta.pairs * torch.index_select(g, 0, beta.pair_index[:, 1])
        return PairMatrix(beta.first, pairs, beta.pair_index, beta.num_meas).normalised(), xi
    scaled = torch.cat([beta[:, :1], beta[:, 1:] * g[None, :]], dim=1)
    return scaled / scaled.sum(1, keepdim=True).clamp_min(torch.finfo(beta.dtype).tiny), xi


def uses_score(tables: Sequence[Sequence[float]]) -> bool:
    return any(len(t) and any(abs(v) > 0.0 for v in t) for t in tables)


def log_ratio_rows(tables: Sequence[Sequence[float]], dtype: torch.dtype, device: torch.device | str = "cpu"
                   ) -> torch.Tensor:
    """[C, K] table of the classes' score log ratios (an empty table: zeros); all non-empty ones need one K."""
    sizes = {len(t) for t in tables if len(t)}
    if len(sizes) > 1:
        raise ValueError(f"score_log_ratio tables of the classes have different bin counts {sorted(sizes)}")
    bins = sizes.pop() if sizes else 1
    return torch.tensor([list(t) if len(t) else [0.0] * bins for t in tables], dtype=dtype, device=device)


def batched_score_log_ratio(score: torch.Tensor, zcls: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """log g_j [J] of stacked measurements of several classes (class index zcls [J], rows [C, K])."""
    return rows[zcls, _bin_index(score, rows.shape[1])]

