"""Closed-form Gaussian beliefs of the linear-Gaussian models: the birth belief and the Kalman prediction.

Shared by the Gaussian backend (`bp.gaussian`), whose beliefs are Gaussian throughout, and the particle
backend's lazy births (`bp.particle_beliefs.ParticleBeliefs`), whose new POs stay Gaussian until first gated.
"""

from __future__ import annotations

import torch


def birth_gaussian(z: torch.Tensor, gain: torch.Tensor, var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean [J, d], covariance [J, d, d]) of the birth belief f_u(x) f(z_j | x), normalised
    (`table.birth_belief`): N((z_p, gain z_v, 0), diag(var)); gain [J], var [J, d]; in z's dtype."""
    mean = torch.zeros(z.shape[0], var.shape[-1], dtype=z.dtype, device=z.device)
    mean[:, 0:2] = z[:, 0:2]
    mean[:, 2:4] = gain[..., None] * z[:, 2:4]
    return mean, torch.diag_embed(var.to(z.dtype))


def predict_covariance(cov: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """F P F^T for symmetric P [N, d, d] as two plain matrix products: Y = P F^T, F P F^T = Y^T F^T (P = P^T).
    A broadcast F @ P would be a batched product of N small matrices, slower at the tracker's sizes."""
    num, dim = cov.shape[0], cov.shape[1]
    y = (cov.reshape(-1, dim) @ f.T).reshape(num, dim, dim)
    return (y.mT.reshape(-1, dim) @ f.T).reshape(num, dim, dim)


def kalman_prediction(mean: torch.Tensor, cov: torch.Tensor, f: torch.Tensor, q: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """The prediction of Gaussian beliefs through x' = F x + w, w ~ N(0, Q): m <- F m, P <- F P F^T + Q.
    mean [N, d], cov [N, d, d], f [d, d] or one per belief [N, d, d] (the per-scene time steps of
    `bp.scene_batch`), q [d, d] or one per belief [N, d, d]."""
    if f.dim() == 3:
        return (f @ mean[:, :, None])[:, :, 0], f @ cov @ f.mT + q
    return mean @ f.T, predict_covariance(cov, f) + q


def class_kalman_prediction(mean: torch.Tensor, cov: torch.Tensor, motion, dt: float | torch.Tensor,
                            cls: torch.Tensor, driving_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`kalman_prediction` of beliefs of classes cls [N] through `motion` (a `bp.models.MotionModel`) with each
    class's driving noise std (driving_std [C]); dt a number, or one per class row [C] (`bp.scene_batch`)."""
    po_dt = torch.index_select(dt, 0, cls) if isinstance(dt, torch.Tensor) else dt
    f = motion.transition_matrix(po_dt, mean.dtype, mean.device)
    q = motion.noise_covariance(po_dt, mean.dtype, mean.device, torch.index_select(driving_std, 0, cls))
    return kalman_prediction(mean, cov, f, q)
