"""Particle operations on batches of POs: birth sampling, re-weighting, systematic resampling, MMSE.

Particles are [N, d, P], component-major (each state component of a PO is one contiguous row of its P
particles: the prediction, the likelihood and the means run as contiguous passes), with equal weights
between time steps (after resampling).
"""

from __future__ import annotations

import torch

from nebp_lightning.bp.kalman import birth_gaussian
from nebp_lightning.bp.messages import mixture_weights
from nebp_lightning.bp.noise import FreshNormals, normal_source


def sample_birth_particles(z: torch.Tensor, gain: torch.Tensor, var: torch.Tensor, num_particles: int,
                           noise: FreshNormals | torch.Generator | None = None, dtype: torch.dtype | None = None
                           ) -> torch.Tensor:
    """Particles [J, d, P] of new POs: samples of f_u(x) f(z_j | x), normalised, the Gaussian
    N((z_p, gain z_v, 0), diag(var)) of `table.birth_belief`; gain [J], var [J, d]; dtype: of the particles
    (default z's)."""
    num_meas, state_dim = z.shape[0], var.shape[-1]
    dtype = dtype or z.dtype
    u = normal_source(noise).draw((num_meas, state_dim, num_particles), dtype, z.device)  # read-only
    mean = birth_gaussian(z, gain, var)[0].to(dtype)[:, :, None]
    std = var.sqrt().to(dtype)[:, :, None]
    return torch.addcmul(mean, u, std)


def gaussian_particles(mean: torch.Tensor, cov: torch.Tensor, num_particles: int,
                       noise: FreshNormals | torch.Generator | None, dtype: torch.dtype
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """num_particles samples [D, d, P] in dtype of each Gaussian N(mean [D, d], cov [D, d, d]), and ok [D]:
    False where the covariance could not be factorised (those samples are not valid). The d x d
    factorisation is in float64, with a 1e-9 relative jitter."""
    cov = cov.to(torch.float64)
    scale = torch.diagonal(cov, dim1=1, dim2=2).mean(1).clamp_min(1e-12)
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    chol, info = torch.linalg.cholesky_ex(cov + 1e-9 * scale[:, None, None] * eye)
    u = normal_source(noise).draw((mean.shape[0], mean.shape[1], num_particles), dtype, mean.device)  # read-only
    return torch.baddbmm(mean.to(dtype)[:, :, None], chol.to(dtype), u), info == 0


def posterior_weights(shape: torch.Tensor, pair_index: torch.Tensor, p_legacy: torch.Tensor,
                      missed_detection_share: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Belief update of legacy POs with particles: the mixture of `messages.mixture_weights` as particle weights,
        p(a_i = 0) s_i  +  sum_j p(a_i = j) l_ij^(p) / mean_p l_ij^(p),
    normalised (divided by P r_i'). shape [K, P] holds l_ij^(p) / mean_p l_ij^(p) of the gated pairs (sorted
    by PO). A PO without gated pairs keeps equal weights, so the weights are formed only for the POs `rows`
    that have pairs. Returns (existence [I], rows [I'], weights [I', P]); the weights are outside the
    gradient path (they only drive the resampling).
    """
    existence, missed, pair_prob = mixture_weights(p_legacy, pair_index, missed_detection_share)
    rows, slot = torch.unique_consecutive(pair_index[:, 0], return_inverse=True)
    num_particles, dtype = shape.shape[1], shape.dtype
    mixture = missed[rows].to(dtype)[:, None].expand(len(rows), num_particles)
    mixture = mixture.index_add(0, slot, pair_prob.to(dtype)[:, None] * shape)
    weights = mixture / mixture.sum(1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    return existence, rows, weights


def systematic_resample(particles: torch.Tensor, weights: torch.Tensor,
                        generator: torch.Generator | None = None) -> torch.Tensor:
    """Systematic resampling of every PO at once: particles [N, d, P], weights [N, P] summing to 1.

    With one offset u_n ~ U[0, 1) per PO, the output slots m = 0..P-1 sit at (m + u) / P, and particle k
    fills the slots from t_{k-1} to t_k - 1, t_k = floor(P c_k - u) + 1 the number of slots at or below
    its cumulative weight c_k (accumulated in float64). The ancestor of slot m is then the number of
    particles starting at or before m, minus one: a scatter of ones at the starts t_{k-1} and a cumulative
    sum, O(N P), no search (equal to searchsorted((m + u) / P), and cheaper than expanding the copy
    counts with repeat_interleave). Outside the gradient path (the indices are discrete): the
    result is detached.
    """
    num, num_particles = weights.shape
    if num == 0:
        return particles.detach()
    w = weights.detach().to(torch.float64)
    cdf = torch.cumsum(w, 1)
    cdf = cdf / cdf[:, -1:].clamp_min(torch.finfo(w.dtype).tiny)
    cdf[:, -1] = 1.0
    offsets = torch.rand(num, 1, dtype=w.dtype, device=w.device, generator=generator)
    starts = torch.zeros(num, num_particles, dtype=torch.long, device=w.device)
    starts[:, 1:] = (torch.floor(num_particles * cdf[:, :-1] - offsets) + 1.0).clamp_(0.0, num_particles)
    marks = torch.zeros(num, num_particles + 1, dtype=torch.int32, device=w.device)
    marks.scatter_add_(1, starts, torch.ones(1, 1, dtype=torch.int32, device=w.device).expand(num, num_particles))
    ancestors = torch.cumsum(marks[:, :num_particles], 1, dtype=torch.long).sub_(1)
    index = ancestors.view(num, 1, num_particles).expand(num, particles.shape[1], num_particles)
    return torch.gather(particles.detach(), 2, index)


def degenerate(weights: torch.Tensor, ess_fraction: torch.Tensor) -> torch.Tensor:
    """[N] bool: the POs whose weights [N, P] have degenerated, effective sample size 1 / sum_p w_p^2 below
    ess_fraction * P (one fraction per PO)."""
    w = weights.detach().to(torch.float64)
    return 1.0 / (w * w).sum(1) < ess_fraction * weights.shape[1]


def moment_matched_redraw(particles: torch.Tensor, weights: torch.Tensor,
                          noise: FreshNormals | torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Particles [D, d, P] drawn from the Gaussian with the mean and covariance of the weighted particles
    [D, d, P] (weights [D, P]), and ok [D]: False where the covariance could not be factorised (such a PO
    is resampled instead). Replaces the resampling of the `degenerate` POs.

    Why: position and velocity are both measured, so a bootstrap update keeps ~15 % of the particles for a
    typical innovation and far fewer in the tails; systematic resampling then leaves a few distinct
    ancestors, the driving noise (dt^3/6 sigma in position) barely spreads them again, and the cloud
    under-represents the posterior spread: its variance falls below the Kalman update's where the ESS is a
    few percent of P (`tracker.params.rejuvenation_ess`; the AMOTA it gains: docs/results.md).
    Detached, outside the gradient path like the resampling.
    """
    # In the particles' dtype (float32: centred moments lose nothing), the 6 x 6 factorisation in float64.
    dtype = particles.dtype
    w = weights.detach().to(dtype)
    x = particles.detach()  # [D, d, P]
    mean = torch.bmm(x, w[:, :, None])  # [D, d, 1]
    centred = x - mean
    cov = torch.bmm(centred * w[:, None, :], centred.mT)
    return gaussian_particles(mean[:, :, 0], cov, x.shape[2], noise, dtype)


def mmse(particles: torch.Tensor, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """MMSE estimates [N, d] of equally weighted particles [N, d, P], returned in dtype.

    Summed in the particles' own dtype (torch's cascade summation keeps float32 means of 10^4 particles at
    2 km from the origin within 3e-4 m) and then converted: accumulating in float64 is 4x slower.
    """
    return particles.mean(2).to(dtype)
