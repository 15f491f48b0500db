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

from nebp_lightning.bp.models import PositionVelocityMeasurement
from nebp_lightning.bp.params import ClassParams

LOG_MAX = 700.0  # exp(700) is still finite in float64
GATE_SAMPLES = 256  # particles per PO from which the gate's spread is estimated
# exp(x - max) is floored at exp(EXP_FLOOR) (relative to a PO's best particle, negligible): below float32's
# normal range exp and the products after it take a slow path, 30x slower (measured).
EXP_FLOOR = -80.0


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


def log_clutter_density(params: ClassParams) -> float:
    """log f_FA: uniform on the ROI square (side 2 * roi_half_width) and on [-v_max, v_max]^2 in velocity."""
    area = (2.0 * params.roi_half_width) ** 2
    velocity_volume = (2.0 * params.clutter_vel_max) ** 2
    return -math.log(area) - math.log(velocity_volume)


def gate_pairs(predicted_mean: torch.Tensor, predicted_var: torch.Tensor, z: torch.Tensor,
               meas: PositionVelocityMeasurement, gate_sigma: float) -> torch.Tensor:
    """Indices [K, 2] of (PO, measurement) pairs inside the gate, sorted by PO.

    predicted_mean, predicted_var: [I, 4] per-component mean and variance of the predicted measurement H x.
    The gate adds the measurement noise and uses a diagonal Mahalanobis distance: cheap, [I, J, 4].
    """
    var = predicted_var + meas.std(z.dtype).to(z.device) ** 2
    return torch.nonzero(gate_distance2(predicted_mean, var, z) < gate_sigma**2)


def gate_distance2(predicted_mean: torch.Tensor, total_var: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """[I, J] diagonal Mahalanobis distances^2 of z_j to H m_i with per-component variances total_var [I, 4]."""
    return (((z[None, :, :] - predicted_mean[:, None, :]) ** 2) / total_var[:, None, :]).sum(-1)


def pair_log_likelihood(centred: torch.Tensor, centre: torch.Tensor, z: torch.Tensor, pair_index: torch.Tensor,
                        meas: PositionVelocityMeasurement | None, rows: torch.Tensor | None = None,
                        inv_std: torch.Tensor | None = None, log_normaliser: torch.Tensor | None = None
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
    pair_index sorted by PO. rows: when given, `centred` holds only the POs `rows` (the sorted distinct POs
    of pair_index), in order. inv_std [I', 4] (1 / measurement std per row) and log_normaliser [K] replace
    `meas` (batched classes).
    """
    num_pairs, num_particles = pair_index.shape[0], centred.shape[2]
    dtype = centred.dtype
    if num_pairs == 0:
        return z.new_zeros(0), centred.new_zeros(0, num_particles)
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    pos, inverse, counts = torch.unique_consecutive(pi, return_inverse=True, return_counts=True)
    slot = torch.arange(num_pairs, device=z.device) - (torch.cumsum(counts, 0) - counts)[inverse]
    if inv_std is None:
        inv_std = (1.0 / meas.std(z.dtype).to(z.device)).expand(len(pos), 4)
        log_normaliser = meas.log_normaliser()
    y = (centred if rows is not None else centred[pos]) * inv_std.to(dtype)[:, :, None]  # [I', 4, P]
    width = int(counts.max())
    d = torch.zeros(len(pos), width, 4, dtype=z.dtype, device=z.device)
    d[inverse, slot] = (z[pj] - centre[pi]) * inv_std[inverse]
    cross = torch.bmm(d.to(dtype), y).sub_(0.5 * (y * y).sum(1)[:, None, :])  # [I', Jmax, P]
    term = torch.index_select(cross.reshape(-1, num_particles), 0, inverse * width + slot)  # [K, P]
    norm = log_normaliser if torch.is_tensor(log_normaliser) else torch.tensor(log_normaliser, dtype=z.dtype)
    return norm - 0.5 * (d[inverse, slot] ** 2).sum(-1), term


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


def centred_measurements(particles: torch.Tensor, mean: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """H x^(p) - c_i [I', 4, P] of the POs `rows`, in the particles' dtype (the input of pair_log_likelihood)."""
    centred = torch.index_select(particles[:, :4], 0, rows)
    return centred.sub_(mean[rows].to(particles.dtype)[:, :, None])


def legacy_messages(
    particles: torch.Tensor,
    existence: torch.Tensor,
    z: torch.Tensor,
    params: ClassParams,
    meas: PositionVelocityMeasurement,
    predicted_mean: torch.Tensor | None = None,
) -> LegacyMessages:
    """beta for legacy POs with particles [I, d, P] (equal weights) and predicted existence r [I].

    Particles may be float32; likelihood ratios, beta and the shares are in z's dtype (float64).
    predicted_mean: [I, 4] mean of H x^(p), if the caller has it already (it is recomputed otherwise).
    """
    num_legacy, num_particles = particles.shape[0], particles.shape[2]
    num_meas = z.shape[0]
    if num_meas and num_legacy:
        mean, var = predicted_moments(particles, z.dtype, predicted_mean)
        pair_index = gate_pairs(mean, var, z, meas, params.gate_sigma)
        rows = torch.unique_consecutive(pair_index[:, 0])
        offset, term = pair_log_likelihood(centred_measurements(particles, mean, rows), mean, z, pair_index, meas,
                                           rows)
    else:
        pair_index = torch.zeros(0, 2, dtype=torch.long, device=z.device)
        offset, term = z.new_zeros(0), particles.new_zeros(0, num_particles)
    log_mean_l, shape = particle_pair_messages(offset, term, log_likelihood_ratio_constant(params))
    beta, share = beta_from_likelihoods(existence, log_mean_l, pair_index, num_legacy, num_meas,
                                         params.detection_prob)
    return LegacyMessages(beta=beta, pair_index=pair_index, shape=shape, missed_detection_share=share)


def log_likelihood_ratio_constant(params: ClassParams) -> float:
    """log p_d - log mu_FA - log f_FA: turns log f(z | x) into log l of eq. (DA_beta)."""
    return math.log(params.detection_prob) - math.log(params.clutter_mean) - log_clutter_density(params)


def particle_pair_messages(offset: torch.Tensor, term: torch.Tensor, ratio_const: float | torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """(log mean_p l_ij^(p) [K] in offset's dtype, l_ij^(p) / mean_p l_ij^(p) [K, P] in term's dtype) from
    log f = offset + term (`pair_log_likelihood`) by a max-shifted exp; ratio_const is
    `log_likelihood_ratio_constant`, a number or one per pair [K]. The sum over particles is in float64."""
    num_particles = term.shape[1]
    if term.shape[0] == 0:
        return offset.clone(), term.clone()
    top = term.amax(1, keepdim=True)
    shape = (term - top).clamp_min_(EXP_FLOOR).exp_()  # in (0, 1], 1 at the best particle
    total = shape.sum(1, dtype=torch.float64)
    log_mean_l = offset + ratio_const + top[:, 0].to(offset.dtype) + (total / num_particles).log().to(offset.dtype)
    return log_mean_l, shape.mul_((num_particles / total).to(term.dtype)[:, None])


def beta_from_likelihoods(existence: torch.Tensor, log_mean_l: torch.Tensor, pair_index: torch.Tensor,
                          num_legacy: int, num_meas: int, detection_prob: float | torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Row-normalised beta [I, J+1] from log mean_p l_ij of the gated pairs, and the missed-detection share.

    Shared by the particle and the Gaussian backends (for the latter log_mean_l is the closed-form
    log of p_d N(z_j; H m_i, S_i) / (mu_FA f_FA)). detection_prob: p_d, a number or one per PO [I].
    """
    dtype, device = existence.dtype, existence.device
    tiny = torch.finfo(dtype).tiny
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    r = existence.clamp(0.0, 1.0)
    missed = r * (1.0 - detection_prob)
    beta0 = missed + (1.0 - r)
    log_beta = torch.full((num_legacy, num_meas + 1), -math.inf, dtype=dtype, device=device)
    log_beta[:, 0] = beta0.clamp_min(tiny).log()
    log_beta = log_beta.index_put((pi, pj + 1), r.clamp_min(tiny).log()[pi] + log_mean_l)
    beta = torch.softmax(log_beta, 1) if num_legacy else log_beta.exp()
    return beta, missed / beta0.clamp_min(tiny)


def new_po_log_evidence(params: ClassParams) -> tuple[float, float]:
    """(c, v) with log(xi_j - 1) = c - |z_j,v|^2 / (2 v): the constant and the velocity variance of eq. DA_xi."""
    var = params.birth_vel_std**2 + params.meas_std_vel**2
    area = (2.0 * params.roi_half_width) ** 2
    const = (math.log(params.birth_mean) - math.log(area) - math.log(2.0 * math.pi * var)
             - math.log(params.clutter_mean) - log_clutter_density(params))
    return const, var


def new_po_messages(z: torch.Tensor, params: ClassParams) -> torch.Tensor:
    """xi [J] = 1 + mu_u int f_u(x) f(z_j | x) dx / (mu_FA f_FA(z_j)) (eq. DA_xi).

    With f_u uniform on the ROI in position and N(0, s_b^2 I) in velocity, the integral is
    N(z_v; 0, (s_b^2 + s_v^2) I) / |ROI| (position mass inside the ROI taken as 1).
    """
    const, var = new_po_log_evidence(params)
    return xi_from_log_evidence(z, const, var)


def xi_from_log_evidence(z: torch.Tensor, const: float | torch.Tensor, var: float | torch.Tensor) -> torch.Tensor:
    """xi_j = 1 + exp(c - |z_j,v|^2 / (2 v)); c and v numbers or one per measurement [J]."""
    log_evidence = const - 0.5 * (z[:, 2:4] ** 2).sum(1) / var
    return 1.0 + log_evidence.clamp(max=LOG_MAX).exp()
