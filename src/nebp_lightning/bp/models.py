"""Motion and measurement models: small classes so that others can be added.

The state layout is [p_x, p_y, v_x, v_y, (a_x, a_y)]: 2-D position, velocity and, for the
constant-acceleration model of the paper (Sec. IV-A), acceleration. The measurement is
z = [p_x, p_y, v_x, v_y] with linear Gaussian noise.
"""

from __future__ import annotations

import math

import torch

from nebp_lightning.bp.noise import FreshNormals, normal_source
from nebp_lightning.errors import ConfigError


class MotionModel:
    """A linear motion model x_k = F(dt) x_{k-1} + W(dt) u, u ~ N(0, sigma^2 I_2) (discrete driving noise)."""

    state_dim: int
    name: str

    def __init__(self, driving_noise_std: float) -> None:
        if not driving_noise_std > 0.0:
            raise ConfigError(f"driving_noise_std must be positive, got {driving_noise_std!r}")
        self.driving_noise_std = float(driving_noise_std)

    def _axis_transition(self, dt):
        """The transition of one axis (position, velocity, ...): unit upper-triangular, which
        `predict_particles` relies on to propagate in place. Its entries are numbers, or tensors [N] where
        dt is one per PO [N] (entries that do not depend on dt stay numbers)."""
        raise NotImplementedError

    def _axis_noise_gain(self, dt):
        raise NotImplementedError

    def transition_matrix(self, dt: float | torch.Tensor, dtype=torch.float64,
                          device: torch.device | str = "cpu") -> torch.Tensor:
        """F(dt) on the full state (axis-interleaved layout [p_x, p_y, v_x, v_y, ...]): [d, d], or [N, d, d]
        for dt [N] (one per PO: the scenes of a `bp.scene_batch` step have their own time steps)."""
        dt = _as_dt(dt, dtype, device)
        return _per_axis(self._axis_transition(dt), dt, dtype, device)

    def noise_gain(self, dt: float | torch.Tensor, dtype=torch.float64,
                   device: torch.device | str = "cpu") -> torch.Tensor:
        """W(dt) [state_dim, 2] (or [N, state_dim, 2] for dt [N]): how the 2-D driving noise enters the state."""
        dt = _as_dt(dt, dtype, device)
        return _per_axis([[g] for g in self._axis_noise_gain(dt)], dt, dtype, device)

    def noise_covariance(self, dt: float | torch.Tensor, dtype=torch.float64, device: torch.device | str = "cpu",
                         noise_std: torch.Tensor | None = None) -> torch.Tensor:
        """Q(dt) = sigma^2 W W^T; noise_std [N] replaces sigma per PO (as in `predict_particles`): [N, d, d]
        (so does dt [N], one per PO)."""
        w = self.noise_gain(dt, dtype, device)
        if noise_std is None:
            return self.driving_noise_std**2 * w @ w.mT
        return noise_std.to(dtype)[:, None, None] ** 2 * (w @ w.mT)

    def predict_particles(self, particles: torch.Tensor, dt: float,
                          noise: "FreshNormals | torch.Generator | None" = None,
                          noise_std: torch.Tensor | None = None) -> torch.Tensor:
        """Propagate particles [N, state_dim, P] (component-major) one step in place, with sampled driving
        noise (standard normals from `noise`: a `bp.noise` source or a generator), and return them;
        noise_std [N] replaces the model's driving_noise_std per PO (the tracker's per-class table), and dt
        may be one per PO [N].

        The per-axis transition is unit upper-triangular (position += dt velocity + ..., velocity += dt
        acceleration), so F x is a few in-place scaled adds of contiguous [N, 2, P] blocks, top block first;
        the noise W u enters each block as one more scaled add of the same [N, 2, P] draws (no matrix
        product into a new tensor)."""
        axis = self._axis_transition(dt)
        gains = self._axis_noise_gain(dt)
        per_row = lambda value: value.to(particles.dtype)[:, None, None]  # noqa: E731
        for i in range(len(axis)):
            block = particles[:, 2 * i:2 * i + 2]
            for j in range(i + 1, len(axis)):
                if isinstance(axis[i][j], torch.Tensor):
                    block.addcmul_(particles[:, 2 * j:2 * j + 2], per_row(axis[i][j]))
                elif axis[i][j] != 0.0:
                    block.add_(particles[:, 2 * j:2 * j + 2], alpha=axis[i][j])
        num, _, num_particles = particles.shape
        u = normal_source(noise).draw((num, 2, num_particles), particles.dtype, particles.device)  # read-only
        if isinstance(dt, torch.Tensor):
            std = per_row(noise_std) if noise_std is not None else self.driving_noise_std
            for i, gain in enumerate(gains):
                particles[:, 2 * i:2 * i + 2].addcmul_(u, per_row(gain) * std)
            return particles
        if noise_std is None:
            for i, gain in enumerate(gains):
                particles[:, 2 * i:2 * i + 2].add_(u, alpha=self.driving_noise_std * gain)
            return particles
        std = noise_std.to(particles.dtype)[:, None, None]
        for i, gain in enumerate(gains):
            particles[:, 2 * i:2 * i + 2].addcmul_(u, std, value=gain)
        return particles


class ConstantAcceleration(MotionModel):
    """Constant acceleration with piecewise-constant white jerk (the paper's model, state in R^6)."""

    state_dim = 6
    name = "constant_acceleration"

    def _axis_transition(self, dt):
        return [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]

    def _axis_noise_gain(self, dt):
        return [dt**3 / 6.0, 0.5 * dt * dt, dt]


class ConstantVelocity(MotionModel):
    """Constant velocity with piecewise-constant white acceleration (state in R^4)."""

    state_dim = 4
    name = "constant_velocity"

    def _axis_transition(self, dt):
        return [[1.0, dt], [0.0, 1.0]]

    def _axis_noise_gain(self, dt):
        return [0.5 * dt * dt, dt]


def _as_dt(dt: float | torch.Tensor, dtype, device) -> float | torch.Tensor:
    return dt.to(dtype=dtype, device=device) if isinstance(dt, torch.Tensor) else dt


def _per_axis(entries: list, dt: float | torch.Tensor, dtype, device) -> torch.Tensor:
    """The per-axis matrix `entries` (numbers, or tensors [N] for dt [N]) on the axis-interleaved state:
    kron(entries, I_2), [k * 2, m * 2], or [N, k * 2, m * 2] for dt [N]."""
    eye = torch.eye(2, dtype=dtype, device=device)
    if not isinstance(dt, torch.Tensor):
        return torch.kron(torch.tensor(entries, dtype=dtype, device=device), eye)
    axis = torch.stack([torch.stack([e if isinstance(e, torch.Tensor) else torch.full_like(dt, e) for e in row], 1)
                        for row in entries], 1)  # [N, k, m]
    num, k, m = axis.shape
    return (axis[:, :, None, :, None] * eye[None, None, :, None, :]).reshape(num, 2 * k, 2 * m)


MOTION_MODELS: dict[str, type[MotionModel]] = {
    ConstantAcceleration.name: ConstantAcceleration,
    ConstantVelocity.name: ConstantVelocity,
}


def make_motion_model(name: str, driving_noise_std: float) -> MotionModel:
    if name not in MOTION_MODELS:
        raise ConfigError(f"unknown motion model {name!r}; known: {sorted(MOTION_MODELS)}")
    return MOTION_MODELS[name](driving_noise_std)


class PositionVelocityMeasurement:
    """z = H x + n, H picks (p_x, p_y, v_x, v_y), n ~ N(0, diag(s_p^2, s_p^2, s_v^2, s_v^2)) (eq. lik_legacy_PO).

    Not in the paper, off by default (outlier_prob = 0): a detector's displaced boxes (its object's box a few
    metres off) as a scale mixture, n ~ (1 - w) N(0, R) + w N(0, R_out), R_out the position variances times
    outlier_scale^2 (velocity unchanged). The outlier component keeps such a box associated with its PO while
    moving the PO's belief far less than the Gaussian would."""

    measurement_dim = 4

    def __init__(self, std_pos: float, std_vel: float, outlier_prob: float = 0.0, outlier_scale: float = 3.0) -> None:
        for name, value in (("meas_std_pos", std_pos), ("meas_std_vel", std_vel)):
            if not value > 0.0:
                raise ConfigError(f"{name} must be positive, got {value!r}")
        if not 0.0 <= outlier_prob < 1.0:
            raise ConfigError(f"outlier_prob must lie in [0, 1), got {outlier_prob!r}")
        if not outlier_scale >= 1.0:
            raise ConfigError(f"outlier_scale must be at least 1, got {outlier_scale!r}")
        self.std_pos = float(std_pos)
        self.std_vel = float(std_vel)
        self.outlier_prob = float(outlier_prob)
        self.outlier_scale = float(outlier_scale)

    def std(self, dtype=torch.float64, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor([self.std_pos, self.std_pos, self.std_vel, self.std_vel], dtype=dtype, device=device)

    def outlier_std(self, dtype=torch.float64, device: torch.device | str = "cpu") -> torch.Tensor:
        """The standard deviations of the outlier component (position times outlier_scale)."""
        k = self.outlier_scale
        return torch.tensor([k * self.std_pos, k * self.std_pos, self.std_vel, self.std_vel], dtype=dtype,
                            device=device)

    def covariance(self, dtype=torch.float64, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.diag(self.std(dtype, device) ** 2)

    def matrix(self, state_dim: int, dtype=torch.float64, device: torch.device | str = "cpu") -> torch.Tensor:
        h = torch.zeros(4, state_dim, dtype=dtype, device=device)
        h[:, :4] = torch.eye(4, dtype=dtype, device=device)
        return h

    def log_normaliser(self) -> float:
        """log of the Gaussian normalising constant (2 pi)^-2 |R|^-1/2."""
        return -2.0 * math.log(2.0 * math.pi) - 2.0 * math.log(self.std_pos) - 2.0 * math.log(self.std_vel)

    def outlier_log_normaliser(self) -> float:
        """log (2 pi)^-2 |R_out|^-1/2 of the outlier component."""
        return self.log_normaliser() - 2.0 * math.log(self.outlier_scale)

    def log_likelihood(self, z: torch.Tensor, predicted: torch.Tensor) -> torch.Tensor:
        """log f(z | x) for z [..., 4] against predicted measurements H x [..., 4] (broadcasting)."""
        r = (z - predicted) / self.std(z.dtype, z.device)
        inlier = -0.5 * (r * r).sum(-1) + self.log_normaliser()
        if self.outlier_prob == 0.0:
            return inlier
        r = (z - predicted) / self.outlier_std(z.dtype, z.device)
        outlier = -0.5 * (r * r).sum(-1) + self.outlier_log_normaliser()
        return torch.logaddexp(inlier + math.log1p(-self.outlier_prob), outlier + math.log(self.outlier_prob))
