"""The per-class parameters of one BP program as tensors: one row per class, gathered per PO or per measurement
with its class index (`cls` [N], `zcls` [J]). A single-class tracker is the same program with one row.

The constants of the model a row holds besides the parameters themselves are computed here: log f_FA, the
likelihood-ratio constant of beta (eq. DA_beta), the new-PO evidence of xi (eq. DA_xi) and the birth belief."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Sequence

import torch

from nebp_lightning.bp.models import MotionModel, PositionVelocityMeasurement
from nebp_lightning.bp.params import ClassParams


def log_clutter_density(params: ClassParams) -> float:
    """log f_FA: uniform on the ROI square (side 2 * roi_half_width) and on [-v_max, v_max]^2 in velocity."""
    area = (2.0 * params.roi_half_width) ** 2
    velocity_volume = (2.0 * params.clutter_vel_max) ** 2
    return -math.log(area) - math.log(velocity_volume)


def log_likelihood_ratio_constant(params: ClassParams) -> float:
    """log p_d - log mu_FA - log f_FA: turns log f(z | x) into log l of eq. (DA_beta)."""
    return math.log(params.detection_prob) - math.log(params.clutter_mean) - log_clutter_density(params)


def new_po_log_evidence(params: ClassParams) -> tuple[float, float]:
    """(c, v) with log(xi_j - 1) = c - |z_j,v|^2 / (2 v): the constant and the velocity variance of eq. DA_xi."""
    var = params.birth_vel_std**2 + params.meas_std_vel**2
    area = (2.0 * params.roi_half_width) ** 2
    const = (math.log(params.birth_mean) - math.log(area) - math.log(2.0 * math.pi * var)
             - math.log(params.clutter_mean) - log_clutter_density(params))
    return const, var


def birth_belief(params: ClassParams, state_dim: int) -> tuple[float, list[float]]:
    """(velocity gain, variances [d]) of the Gaussian f_u(x) f(z_j | x), normalised: mean (z_p, gain z_v, 0),
    covariance diag(variances). Position ~ N(z_p, s_p^2 I) (f_u uniform in position); velocity ~ the Gaussian
    posterior of the prior N(0, s_b^2 I) and the measured velocity; acceleration ~ N(0, s_a^2 I). With an outlier
    component (outlier_prob w, scale k) the position is the scale mixture, moment-matched: ((1 - w) + w k^2) s_p^2."""
    prior_var, meas_var = params.birth_vel_std**2, params.meas_std_vel**2
    w, k = params.outlier_prob, params.outlier_scale
    pos_var = params.meas_std_pos**2 if w == 0.0 else ((1.0 - w) + w * k * k) * params.meas_std_pos**2
    var = [pos_var] * 2 + [prior_var * meas_var / (prior_var + meas_var)] * 2 \
        + [params.birth_acc_std**2] * (state_dim - 4)
    return prior_var / (prior_var + meas_var), var


@dataclass
class ClassTable:
    """[C] (or [C, ...]) tensors of the classes' parameters, all on one device, plus the data association's L
    and tolerance (the largest L and the smallest tolerance of the classes: one association runs on all).

    survival p_s, detection p_d, ratio_const log p_d - log mu_FA - log f_FA (eq. DA_beta), gate2 the squared
    gate, prune T_pru, declare T_dec, rejuvenation_ess, roi half width, xi_const / xi_var (eq. DA_xi),
    driving_std, meas_std / meas_var [C, 4], log_normaliser of f(z | x), birth_gain / birth_var [C, d] of
    `birth_belief`; outlier_log_prob [C, 2]
    (log(1 - w), log w), outlier_std / outlier_var [C, 4] and outlier_log_normaliser of the outlier component of
    f(z | x), has_outliers when some class has w > 0 (`models.PositionVelocityMeasurement`), gate_var [C, 4]
    the noise the gate adds (the outlier component's where w > 0)."""

    survival: torch.Tensor
    detection: torch.Tensor
    ratio_const: torch.Tensor
    gate2: torch.Tensor
    prune: torch.Tensor
    declare: torch.Tensor
    rejuvenation_ess: torch.Tensor
    roi: torch.Tensor
    xi_const: torch.Tensor
    xi_var: torch.Tensor
    driving_std: torch.Tensor
    meas_std: torch.Tensor
    meas_var: torch.Tensor
    log_normaliser: torch.Tensor
    birth_gain: torch.Tensor
    birth_var: torch.Tensor
    outlier_log_prob: torch.Tensor
    outlier_std: torch.Tensor
    outlier_var: torch.Tensor
    outlier_log_normaliser: torch.Tensor
    gate_var: torch.Tensor
    has_outliers: bool
    num_iterations: int
    tolerance: float

    @staticmethod
    def build(params: Sequence[ClassParams], motions: Sequence[MotionModel],
              measurements: Sequence[PositionVelocityMeasurement], dtype: torch.dtype,
              device: torch.device | str = "cpu") -> "ClassTable":
        """The table of classes with these parameters, motion models (one state layout) and measurement models."""
        row = lambda values: torch.tensor(list(values), dtype=dtype, device=device)  # noqa: E731
        births = [birth_belief(p, m.state_dim) for p, m in zip(params, motions)]
        stds = [[m.std_pos, m.std_pos, m.std_vel, m.std_vel] for m in measurements]
        meas_std = torch.tensor(stds, dtype=dtype, device=device).reshape(len(params), 4)
        outlier_std = torch.stack([m.outlier_std(dtype, device) for m in measurements]).reshape(len(params), 4)
        with_outliers = row(m.outlier_prob > 0.0 for m in measurements).bool()[:, None]
        return ClassTable(
            survival=row(p.survival_prob for p in params), detection=row(p.detection_prob for p in params),
            ratio_const=row(log_likelihood_ratio_constant(p) for p in params),
            gate2=row(p.gate_sigma**2 for p in params), prune=row(p.prune_threshold for p in params),
            declare=row(p.declare_threshold for p in params),
            rejuvenation_ess=row(p.rejuvenation_ess for p in params), roi=row(p.roi_half_width for p in params),
            xi_const=row(new_po_log_evidence(p)[0] for p in params), xi_var=row(new_po_log_evidence(p)[1] for p in params),
            driving_std=row(m.driving_noise_std for m in motions), meas_std=meas_std, meas_var=meas_std**2,
            log_normaliser=row(m.log_normaliser() for m in measurements),
            birth_gain=row(b[0] for b in births),
            birth_var=torch.tensor([b[1] for b in births], dtype=dtype, device=device).reshape(len(params), -1),
            outlier_log_prob=torch.tensor([[math.log1p(-m.outlier_prob),
                                            math.log(m.outlier_prob) if m.outlier_prob > 0.0 else -math.inf]
                                           for m in measurements], dtype=dtype, device=device).reshape(len(params), 2),
            outlier_std=outlier_std, outlier_var=outlier_std**2,
            outlier_log_normaliser=row(m.outlier_log_normaliser() for m in measurements),
            gate_var=torch.where(with_outliers, outlier_std**2, meas_std**2),
            has_outliers=any(m.outlier_prob > 0.0 for m in measurements),
            num_iterations=max((p.num_iterations for p in params), default=1),
            tolerance=min((p.tolerance for p in params), default=0.0))

    def repeat(self, times: int) -> "ClassTable":
        """The table of `times` copies of these classes: row b * C + k is class k (`bp.scene_batch`)."""
        return replace(self, **{f.name: torch.cat([getattr(self, f.name)] * times) for f in fields(self)
                                if isinstance(getattr(self, f.name), torch.Tensor)})

    @property
    def device(self) -> torch.device:
        return self.survival.device

    def to(self, device: torch.device | str) -> "ClassTable":
        return replace(self, **{f.name: getattr(self, f.name).to(device) for f in fields(self)
                                if isinstance(getattr(self, f.name), torch.Tensor)})
