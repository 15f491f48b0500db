"""Particle operations on batches of POs: birth sampling, re-weighting, systematic resampling, MMSE.

Particles are [N, P, d] with equal weights between time steps (after resampling).
"""

from __future__ import annotations

import torch

from nebp_lightning.bp.models import MotionModel
from nebp_lightning.bp.params import ClassParams


def sample_birth_particles(z: torch.Tensor, params: ClassParams, motion: MotionModel, num_particles: int,
                           generator: torch.Generator | None = None) -> torch.Tensor:
    """Particles [J, P, d] of the new POs: samples of f_u(x) f(z_j | x), normalised.

    Position ~ N(z_p, s_p^2 I) (f_u uniform in position); velocity ~ the Gaussian posterior of the prior
    N(0, s_b^2 I) and the measured velocity; acceleration (if in the state) ~ N(0, s_a^2 I).
    """
    num_meas = z.shape[0]
    noise = torch.randn(num_meas, num_particles, motion.state_dim, dtype=z.dtype, device=z.device,
                        generator=generator)
    prior_var, meas_var = params.birth_vel_std**2, params.meas_std_vel**2
    gain = prior_var / (prior_var + meas_var)
    vel_std = (prior_var * meas_var / (prior_var + meas_var)) ** 0.5
    x = torch.empty_like(noise)
    x[..., 0:2] = z[:, None, 0:2] + params.meas_std_pos * noise[..., 0:2]
    x[..., 2:4] = gain * z[:, None, 2:4] + vel_std * noise[..., 2:4]
    if motion.state_dim > 4:
        x[..., 4:] = params.birth_acc_std * noise[..., 4:]
    return x


def posterior_weights(log_shape: torch.Tensor, pair_index: torch.Tensor, p_legacy: torch.Tensor,
                      missed_detection_share: torch.Tensor, num_particles: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Belief update of legacy POs (paper Sec. III-A, belief f~(y_i, a_i) marginalised over a_i).

    The belief of PO i for r = 1 is the mixture over its association a_i of the particle densities
        p(a_i = 0) s_i  +  sum_j p(a_i = j) l_ij^(p) / mean_p l_ij^(p),   s_i = r (1 - p_d) / beta_i(0),
    so the existence probability is r_i' = p(a_i = 0) s_i + sum_{j >= 1} p(a_i = j) and the normalised
    particle weights are the mixture divided by P r_i'. Returns (existence [I], weights [I, P]).
    """
    num_legacy = p_legacy.shape[0]
    missed = p_legacy[:, 0] * missed_detection_share
    existence = missed + p_legacy[:, 1:].sum(1)
    mixture = missed[:, None].expand(num_legacy, num_particles)
    if pair_index.shape[0]:
        pair_prob = p_legacy[pair_index[:, 0], pair_index[:, 1] + 1]
        mixture = mixture.index_add(0, pair_index[:, 0], pair_prob[:, None] * log_shape.exp())
    weights = mixture / mixture.sum(1, keepdim=True).clamp_min(torch.finfo(mixture.dtype).tiny)
    return existence, weights


def systematic_resample(particles: torch.Tensor, weights: torch.Tensor,
                        generator: torch.Generator | None = None) -> torch.Tensor:
    """Systematic resampling of every PO at once: particles [N, P, d], weights [N, P] summing to 1.

    Outside the gradient path (the indices are discrete): the result is detached.
    """
    num, num_particles = weights.shape
    if num == 0:
        return particles.detach()
    w = weights.detach()
    cdf = torch.cumsum(w, 1)
    cdf = cdf / cdf[:, -1:].clamp_min(torch.finfo(w.dtype).tiny)
    offsets = torch.rand(num, 1, dtype=w.dtype, device=w.device, generator=generator)
    positions = (torch.arange(num_particles, dtype=w.dtype, device=w.device)[None, :] + offsets) / num_particles
    index = torch.searchsorted(cdf.contiguous(), positions.contiguous()).clamp_max(num_particles - 1)
    return torch.gather(particles.detach(), 1, index[..., None].expand(-1, -1, particles.shape[-1]))


def mmse(particles: torch.Tensor) -> torch.Tensor:
    """MMSE estimates [N, d] of equally weighted particles [N, P, d]."""
    return particles.mean(1)
