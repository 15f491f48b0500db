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


@dataclass
class LegacyMessages:
    """beta and what the belief update needs from the particles.

    beta: [I, J+1] row-normalised beta (the paper's beta_hat of Sec. III-C); gated-out pairs are exactly 0.
    pair_index: [K, 2] long (i, j) with 0-based measurement index j, the gated pairs.
    log_shape: [K, P] log of l_ij^(p) / mean_p l_ij^(p): the particle re-weighting of each pair.
    missed_detection_share: [I] beta_i(0) restricted to r = 1, divided by beta_i(0):
        r_i (1 - p_d) / (r_i (1 - p_d) + 1 - r_i).
    """

    beta: torch.Tensor
    pair_index: torch.Tensor
    log_shape: torch.Tensor
    missed_detection_share: torch.Tensor


def log_clutter_density(params: ClassParams) -> float:
    """log f_FA: uniform on the ROI square (side 2 * roi_half_width) and on [-v_max, v_max]^2 in velocity."""
    area = (2.0 * params.roi_half_width) ** 2
    velocity_volume = (2.0 * params.clutter_vel_max) ** 2
    return -math.log(area) - math.log(velocity_volume)


def gate_pairs(predicted: torch.Tensor, z: torch.Tensor, meas: PositionVelocityMeasurement, gate_sigma: float
               ) -> torch.Tensor:
    """Indices [K, 2] of (PO, measurement) pairs inside the gate.

    predicted: [I, P, 4] predicted measurements H x^(p). The gate uses the per-component spread of the
    predicted measurement plus the measurement noise (a diagonal Mahalanobis distance): cheap, [I, J, 4].
    """
    mean = predicted.mean(1)
    var = predicted.var(1, unbiased=False) + meas.std(z.dtype).to(z.device) ** 2
    d2 = (((z[None, :, :] - mean[:, None, :]) ** 2) / var[:, None, :]).sum(-1)
    return torch.nonzero(d2 < gate_sigma**2)


def legacy_messages(
    particles: torch.Tensor,
    existence: torch.Tensor,
    z: torch.Tensor,
    params: ClassParams,
    meas: PositionVelocityMeasurement,
) -> LegacyMessages:
    """beta for legacy POs with particles [I, P, d] (equal weights) and predicted existence r [I]."""
    num_legacy, num_particles = particles.shape[0], particles.shape[1]
    num_meas = z.shape[0]
    predicted = particles[..., :4]
    pair_index = gate_pairs(predicted, z, meas, params.gate_sigma) if num_meas and num_legacy else \
        torch.zeros(0, 2, dtype=torch.long, device=z.device)
    pi, pj = pair_index[:, 0], pair_index[:, 1]

    log_ratio_const = math.log(params.detection_prob) - math.log(params.clutter_mean) - log_clutter_density(params)
    log_l = meas.log_likelihood(z[pj][:, None, :], predicted[pi]) + log_ratio_const  # [K, P]
    log_mean_l = torch.logsumexp(log_l, 1) - math.log(num_particles)  # log mean_p l_ij^(p)
    log_shape = log_l - log_mean_l[:, None]

    r = existence.clamp(0.0, 1.0)
    log_r = r.clamp_min(torch.finfo(r.dtype).tiny).log()
    missed = r * (1.0 - params.detection_prob)
    beta0 = missed + (1.0 - r)
    log_beta = torch.full((num_legacy, num_meas + 1), -math.inf, dtype=z.dtype, device=z.device)
    log_beta = log_beta.index_put((pi, pj + 1), log_r[pi] + log_mean_l)
    log_beta = torch.cat([beta0.clamp_min(torch.finfo(r.dtype).tiny).log()[:, None], log_beta[:, 1:]], 1)
    beta = torch.softmax(log_beta, 1) if num_legacy else log_beta.exp()
    share = missed / beta0.clamp_min(torch.finfo(r.dtype).tiny)
    return LegacyMessages(beta=beta, pair_index=pair_index, log_shape=log_shape, missed_detection_share=share)


def new_po_messages(z: torch.Tensor, params: ClassParams) -> torch.Tensor:
    """xi [J] = 1 + mu_u int f_u(x) f(z_j | x) dx / (mu_FA f_FA(z_j)) (eq. DA_xi).

    With f_u uniform on the ROI in position and N(0, s_b^2 I) in velocity, the integral is
    N(z_v; 0, (s_b^2 + s_v^2) I) / |ROI| (position mass inside the ROI taken as 1).
    """
    var = params.birth_vel_std**2 + params.meas_std_vel**2
    log_velocity_marginal = -0.5 * (z[:, 2:4] ** 2).sum(1) / var - math.log(2.0 * math.pi * var)
    area = (2.0 * params.roi_half_width) ** 2
    log_evidence = (math.log(params.birth_mean) - math.log(area) + log_velocity_marginal
                    - math.log(params.clutter_mean) - log_clutter_density(params))
    return 1.0 + log_evidence.clamp(max=LOG_MAX).exp()
