"""Legacy-PO messages beta (eq. DA_beta with q of eq. lik_legacy_PO) and new-PO messages xi (eq. DA_xi
with v of eq. lik_new_PO), computed in log space with gating.

Per particle, the likelihood ratio of legacy PO i and measurement j is
    l_ij^(p) = p_d f(z_j | x_i^(p)) / (mu_FA f_FA(z_j)),
and beta_i(j) = r_i mean_p l_ij^(p) (j >= 1), beta_i(0) = r_i (1 - p_d) + (1 - r_i).
f_FA is uniform on the ROI in position and on [-v_max, v_max]^2 in velocity. Pairs outside the gate get
beta_i(j) = 0 exactly and are never evaluated over particles: only the K gated pairs carry a [K, P] tensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from nebp_lightning.bp.association import PAIRS_MIN_ENTRIES, PairMatrix
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.bp.table import log_clutter_density  # noqa: F401  (re-exported: imported from here)

LOG_MAX = 700.0  # exp(700) is still finite in float64
GATE_SAMPLES = 256  # particles per PO from which the gate's spread is estimated
# exp(x - max) is floored at exp(EXP_FLOOR) (relative to a PO's best particle, negligible): below float32's
# normal range exp and the products after it take the much slower denormal path (scripts/bench_step.py).
EXP_FLOOR = -80.0
GATE_DENSE_MAX_ENTRIES = 20000  # I * J above which the gate visits the pairs of the same class only


@dataclass
class LegacyMessages:
    """beta and what the belief update needs from the particles.

    beta: [I, J+1] row-normalised beta (the paper's beta_hat of Sec. III-C); gated-out pairs are exactly 0.
    pair_index: [K, 2] long (i, j) with 0-based measurement index j, the gated pairs.
    shape: [K, P] l_ij^(p) / mean_p l_ij^(p) (in the particles' dtype): the particle re-weighting of each pair.
    missed_detection_share: [I] beta_i(0) restricted to r = 1, divided by beta_i(0):
        r_i (1 - p_d) / (r_i (1 - p_d) + 1 - r_i).
    """

    beta: torch.Tensor
    pair_index: torch.Tensor
    shape: torch.Tensor
    missed_detection_share: torch.Tensor


def gate(predicted_mean: torch.Tensor, predicted_var: torch.Tensor, cls: torch.Tensor, z: torch.Tensor,
         zcls: torch.Tensor, table: ClassTable, layout: str = "auto") -> torch.Tensor:
    """Indices [K, 2] of the (PO, measurement) pairs of the same class inside the gate, sorted by PO (then by
    measurement).

    predicted_mean, predicted_var: [I, 4] per-component mean and variance of the predicted measurement H x;
    cls [I] and zcls [J] (sorted) the classes of the POs and measurements. The gate adds the measurement noise
    (the outlier component's where the class has one: `ClassTable.gate_var`) and uses a diagonal Mahalanobis
    distance below the class's gate_sigma^2. layout "dense" computes it for
    all I x J pairs, "classes" only for the sum_c I_c J_c pairs of the same class (`same_class_pairs`: the
    classes of many scenes in one `bp.scene_batch` step); "auto" takes "classes" above GATE_DENSE_MAX_ENTRIES
    = I * J entries when fewer than half of them are of the same class. Both give the same pairs.
    """
    if not (len(cls) and len(z)):
        return torch.zeros(0, 2, dtype=torch.long, device=z.device)
    total_var = predicted_var + torch.index_select(table.gate_var, 0, cls)
    gate2 = torch.index_select(table.gate2, 0, cls)
    num_classes, counts = len(table.gate2), None
    if layout == "auto":
        layout = "dense"
        if len(cls) * len(z) > GATE_DENSE_MAX_ENTRIES:
            counts = torch.bincount(cls, minlength=num_classes), torch.bincount(zcls, minlength=num_classes)
            if 2 * int((counts[0] * counts[1]).sum()) < len(cls) * len(z):  # most pairs are of other classes
                layout = "classes"
    if layout == "dense":
        inside = gate_distance2(predicted_mean, total_var, z) < gate2[:, None]
        return torch.nonzero(inside & (cls[:, None] == zcls[None, :]))
    pi, pj = same_class_pairs(cls, zcls, num_classes, counts)
    residual = torch.index_select(z, 0, pj) - torch.index_select(predicted_mean, 0, pi)
    inside = torch.nonzero(((residual**2) / torch.index_select(total_var, 0, pi)).sum(-1)
                           < torch.index_select(gate2, 0, pi)).squeeze(1)
    pi, pj = torch.index_select(pi, 0, inside), torch.index_select(pj, 0, inside)
    order = torch.argsort(pi * len(z) + pj)
    return torch.stack([torch.index_select(pi, 0, order), torch.index_select(pj, 0, order)], 1)


def same_class_pairs(cls: torch.Tensor, zcls: torch.Tensor, num_classes: int, counts=None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """(PO index [M], measurement index [M]) of every pair of the same class, M = sum_c I_c J_c; zcls sorted;
    counts: (POs, measurements) per class when known."""
    device = cls.device
    order = torch.argsort(cls, stable=True)
    po_count, meas_count = counts or (torch.bincount(cls, minlength=num_classes),
                                      torch.bincount(zcls, minlength=num_classes))
    per_class = po_count * meas_count
    pair_class = torch.repeat_interleave(torch.arange(num_classes, device=device), per_class)
    offset = torch.arange(len(pair_class), device=device) - torch.index_select(torch.cumsum(per_class, 0) - per_class,
                                                                             0, pair_class)
    width = torch.index_select(meas_count, 0, pair_class)
    row = torch.div(offset, width, rounding_mode="floor")
    pi = torch.index_select(order, 0, torch.index_select(torch.cumsum(po_count, 0) - po_count, 0, pair_class) + row)
    pj = torch.index_select(torch.cumsum(meas_count, 0) - meas_count, 0, pair_class) + offset - row * width
    return pi, pj


def gate_distance2(predicted_mean: torch.Tensor, total_var: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """[I, J] diagonal Mahalanobis distances^2 of z_j to H m_i with per-component variances total_var [I, 4]."""
    return (((z[None, :, :] - predicted_mean[:, None, :]) ** 2) / total_var[:, None, :]).sum(-1)


def pair_log_likelihood(centred: torch.Tensor, centre: torch.Tensor, z: torch.Tensor, pair_index: torch.Tensor,
                        inv_std: torch.Tensor, log_normaliser: torch.Tensor | float, rows: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """log f(z_j | x_i^(p)) (eq. lik_legacy_PO) of the gated pairs only, as one batched matrix product:
    returned as (offset [K] in z's dtype, particle term [K, P] in the particles' dtype) with
    log f(z_j | x_i^(p)) = offset_k + term_kp (the particle term alone decides the re-weighting).

    The predicted measurements come centred on their PO's mean c_i: y = H x - c_i (small, so float32
    particles lose nothing). In noise-whitened coordinates (divided by the measurement std) the quadratic
    form expands into
        -1/2 |y - d|^2 = (y . d - 1/2 |y|^2) - 1/2 |d|^2,   d = z_j - c_i,
    so the pairs of PO i are one [J_i, 4] x [4, P] product: a batched `bmm` over the POs that have gated
    pairs, padded to the largest J_i (never POs x measurements x particles densely).
    centred: [I, 4, P] (component-major, any float dtype); centre: [I, 4] and z: [J, 4] in float64;
    pair_index sorted by PO. inv_std: 1 / measurement std, [4] or one row per PO with pairs [I', 4];
    log_normaliser: log (2 pi)^-2 |R|^-1/2, a number or one per pair [K]. rows: when given, `centred` holds
    only the POs `rows` (the sorted distinct POs of pair_index), in order.
    """
    num_pairs, num_particles = pair_index.shape[0], centred.shape[2]
    dtype = centred.dtype
    if num_pairs == 0:
        return z.new_zeros(0), centred.new_zeros(0, num_particles)
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    pos, inverse, counts = torch.unique_consecutive(pi, return_inverse=True, return_counts=True)
    slot = torch.arange(num_pairs, device=z.device) - (torch.cumsum(counts, 0) - counts)[inverse]
    inv_std = inv_std.expand(len(pos), 4)
    y = (centred if rows is not None else centred[pos]) * inv_std.to(dtype)[:, :, None]  # [I', 4, P]
    width = int(counts.max())
    d = torch.zeros(len(pos), width, 4, dtype=z.dtype, device=z.device)
    d[inverse, slot] = (z[pj] - centre[pi]) * inv_std[inverse]
    cross = torch.bmm(d.to(dtype), y).sub_(0.5 * (y * y).sum(1)[:, None, :])  # [I', Jmax, P]
    term = torch.index_select(cross.reshape(-1, num_particles), 0, inverse * width + slot)  # [K, P]
    return log_normaliser - 0.5 * (d[inverse, slot] ** 2).sum(-1), term


def predicted_moments(particles: torch.Tensor, dtype: torch.dtype, mean: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean [I, 4], per-component variance [I, 4]) of the predicted measurements H x^(p), in dtype; mean
    is computed unless given.

    The spread comes from an evenly strided subset of GATE_SAMPLES particles (exchangeable after the
    prediction; striding spans every resampled ancestor): a 5-sigma gate moves by a few percent."""
    predicted = particles[:, :4]
    mean = predicted.mean(2).to(dtype) if mean is None else mean[:, :4].to(dtype)
    sub = predicted[:, :, :: max(1, particles.shape[2] // GATE_SAMPLES)] - mean.to(particles.dtype)[:, :, None]
    return mean, (sub * sub).mean(2).to(dtype)


def centred_measurements(particles: torch.Tensor, mean: torch.Tensor, rows: torch.Tensor,
                          particle_rows: torch.Tensor | None = None) -> torch.Tensor:
    """H x^(p) - c_i [I', 4, P] of the POs `rows`, in the particles' dtype (the input of pair_log_likelihood);
    particle_rows: the rows of `particles` that hold them (default: `rows`)."""
    centred = torch.index_select(particles[:, :4], 0, rows if particle_rows is None else particle_rows)
    return centred.sub_(mean[rows].to(particles.dtype)[:, :, None])


def legacy_messages(particles: torch.Tensor, existence: torch.Tensor, cls: torch.Tensor, z: torch.Tensor,
                    zcls: torch.Tensor, table: ClassTable, predicted_mean: torch.Tensor) -> LegacyMessages:
    """beta (eq. DA_beta with q of eq. lik_legacy_PO) of legacy POs with particles [I, d, P] (equal weights),
    predicted existence r [I] and classes cls [I], for measurements z [J] of classes zcls [J].

    Particles may be float32; likelihood ratios, beta and the shares are in z's dtype (float64).
    predicted_mean: [I, >= 4] the MMSE estimate of the predicted particles (`mmse`).
    """
    mean, var = predicted_moments(particles, z.dtype, predicted_mean)
    pair_index = gate(mean, var, cls, z, zcls, table)
    return gated_messages(particles, mean, existence, cls, z, pair_index, table)


def gated_messages(particles: torch.Tensor, mean: torch.Tensor, existence: torch.Tensor, cls: torch.Tensor,
                   z: torch.Tensor, pair_index: torch.Tensor, table: ClassTable,
                   slot: torch.Tensor | None = None) -> LegacyMessages:
    """`legacy_messages` of the gated pairs pair_index [K, 2] (`gate`), the POs centred on mean [I, 4];
    slot [I]: the row of `particles` of each PO (default: PO i is row i). Only the POs with pairs are read."""
    pi = pair_index[:, 0]
    rows = torch.unique_consecutive(pi)
    centred = centred_measurements(particles, mean, rows, None if slot is None else slot[rows])
    offset, term = pair_log_likelihood(centred, mean, z, pair_index, 1.0 / table.meas_std[cls[rows]],
                                       table.log_normaliser[cls[pi]], rows)
    if table.has_outliers:
        offset, term = outlier_mixture(offset, term, *pair_log_likelihood(
            centred, mean, z, pair_index, 1.0 / table.outlier_std[cls[rows]], table.outlier_log_normaliser[cls[pi]],
            rows), table.outlier_log_prob[cls[pi]])
    log_mean_l, shape = particle_pair_messages(offset, term, table.ratio_const[cls[pi]])
    beta, share = beta_from_likelihoods(existence, log_mean_l, pair_index, len(existence), len(z),
                                        table.detection[cls])
    return LegacyMessages(beta=beta, pair_index=pair_index, shape=shape, missed_detection_share=share)


def outlier_mixture(offset: torch.Tensor, term: torch.Tensor, offset_out: torch.Tensor, term_out: torch.Tensor,
                    log_prob: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(offset [K], term [K, P]) of log f = log((1 - w) f_in + w f_out), the scale mixture of
    `models.PositionVelocityMeasurement`, from each component's (`pair_log_likelihood`); log_prob [K, 2] holds
    (log(1 - w), log w) of each pair's class. The term stays in the particles' dtype."""
    offset_in = offset + log_prob[:, 0]
    gap = (offset_out + log_prob[:, 1] - offset_in).to(term.dtype)  # -inf for a class without outliers
    return offset_in, torch.logaddexp(term, gap[:, None] + term_out)


def particle_pair_messages(offset: torch.Tensor, term: torch.Tensor, ratio_const: float | torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """(log mean_p l_ij^(p) [K] in offset's dtype, l_ij^(p) / mean_p l_ij^(p) [K, P] in term's dtype) from
    log f = offset + term (`pair_log_likelihood`) by a max-shifted exp; ratio_const is
    `table.log_likelihood_ratio_constant`, a number or one per pair [K]. The sum over particles is in float64."""
    num_particles = term.shape[1]
    if term.shape[0] == 0:
        return offset.clone(), term.clone()
    top = term.amax(1, keepdim=True)
    shape = (term - top).clamp_min_(EXP_FLOOR).exp_()  # in (0, 1], 1 at the best particle
    total = shape.sum(1, dtype=torch.float64)
    log_mean_l = offset + ratio_const + top[:, 0].to(offset.dtype) + (total / num_particles).log().to(offset.dtype)
    return log_mean_l, shape.mul_((num_particles / total).to(term.dtype)[:, None])


def beta_from_likelihoods(existence: torch.Tensor, log_mean_l: torch.Tensor, pair_index: torch.Tensor,
                          num_legacy: int, num_meas: int, detection_prob: float | torch.Tensor, layout: str = "auto"
                          ) -> tuple["torch.Tensor | PairMatrix", torch.Tensor]:
    """Row-normalised beta [I, J+1] from log mean_p l_ij of the gated pairs, and the missed-detection share.

    Shared by the particle and the Gaussian backends (for the latter log_mean_l is the closed-form
    log of p_d N(z_j; H m_i, S_i) / (mu_FA f_FA)). detection_prob: p_d, a number or one per PO [I].
    layout "pairs" returns beta as an `association.PairMatrix` (column 0 and the pairs), so that a large frame
    (or a `bp.scene_batch` step) never holds an I x J matrix; "dense" as the matrix; "auto" takes pairs above
    PAIRS_MIN_ENTRIES = I * J entries.
    """
    dtype, device = existence.dtype, existence.device
    tiny = torch.finfo(dtype).tiny
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    r = existence.clamp(0.0, 1.0)
    missed = r * (1.0 - detection_prob)
    beta0 = missed + (1.0 - r)
    share = missed / beta0.clamp_min(tiny)
    log_pairs = torch.index_select(r.clamp_min(tiny).log(), 0, pi) + log_mean_l
    if layout == "auto":
        layout = "pairs" if num_legacy * num_meas > PAIRS_MIN_ENTRIES else "dense"
    if layout == "pairs":  # a row softmax over column 0 and the pairs only
        log0 = beta0.clamp_min(tiny).log()
        top = log0.detach().clone().scatter_reduce_(0, pi, log_pairs.detach(), "amax")  # a shift: no gradient
        first, pairs = (log0 - top).exp(), (log_pairs - torch.index_select(top, 0, pi)).exp()
        total = first.index_add(0, pi, pairs)
        return PairMatrix(first / total, pairs / torch.index_select(total, 0, pi), pair_index, num_meas), share
    log_beta = torch.full((num_legacy, num_meas + 1), -math.inf, dtype=dtype, device=device)
    log_beta[:, 0] = beta0.clamp_min(tiny).log()
    log_beta = log_beta.index_put((pi, pj + 1), log_pairs)
    beta = torch.softmax(log_beta, 1) if num_legacy else log_beta.exp()
    return beta, share


def mixture_weights(p_legacy: "torch.Tensor | PairMatrix", pair_index: torch.Tensor,
                    missed_detection_share: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The belief update of the legacy POs (paper Sec. III-A, belief f~(y_i, a_i) marginalised over a_i),
    shared by both belief backends: the belief of PO i for r = 1 is the mixture over its association a_i of
    the predicted belief, weight p(a_i = 0) s_i with s_i = r_i (1 - p_d) / beta_i(0) (the missed-detection
    share), and of the beliefs updated with z_j, weight p(a_i = j); the existence is the mixture's mass
        r_i' = p(a_i = 0) s_i + sum_{j >= 1} p(a_i = j).
    Returns (existence [I], with gradients; missed weights [I] and pair weights [K] of the gated pairs,
    detached: the beliefs are outside the gradient path)."""
    if isinstance(p_legacy, PairMatrix):
        missed = p_legacy.first * missed_detection_share
        return missed + p_legacy.per_po(p_legacy.pairs), missed.detach(), p_legacy.pairs.detach()
    missed = p_legacy[:, 0] * missed_detection_share
    existence = missed + p_legacy[:, 1:].sum(1)
    return existence, missed.detach(), p_legacy[pair_index[:, 0], pair_index[:, 1] + 1].detach()


def new_po_messages(z: torch.Tensor, zcls: torch.Tensor, table: ClassTable) -> torch.Tensor:
    """xi [J] = 1 + mu_u int f_u(x) f(z_j | x) dx / (mu_FA f_FA(z_j)) (eq. DA_xi) of measurements of classes zcls.

    With f_u uniform on the ROI in position and N(0, s_b^2 I) in velocity, the integral is
    N(z_v; 0, (s_b^2 + s_v^2) I) / |ROI| (position mass inside the ROI taken as 1): `table.new_po_log_evidence`.
    """
    const, var = torch.index_select(table.xi_const, 0, zcls), torch.index_select(table.xi_var, 0, zcls)
    return xi_from_log_evidence(z, const, var)


def xi_from_log_evidence(z: torch.Tensor, const: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """xi_j = 1 + exp(c - |z_j,v|^2 / (2 v)); c and v one per measurement [J]."""
    log_evidence = const - 0.5 * (z[:, 2:4] ** 2).sum(1) / var
    return 1.0 + log_evidence.clamp(max=LOG_MAX).exp()
