"""The Gaussian belief backend (`tracker.backend: gaussian`): BP with closed-form messages.

For the linear-Gaussian models of `bp.models` every belief is kept as one Gaussian per PO (mean m_i,
covariance P_i) instead of particles. The messages of the particle tracker then have closed forms:

- prediction: m <- F m, P <- F P F^T + Q (the particle prediction in expectation);
- beta (eq. DA_beta with q of eq. lik_legacy_PO): the integral of f(z_j | x) over the predicted belief is
  the predicted measurement density N(z_j; H m_i, S_i), S_i = H P_i H^T + R, so
  beta_i(j) = r_i p_d N(z_j; H m_i, S_i) / (mu_FA f_FA(z_j)) for the gated pairs (the same diagonal gate as
  the particle tracker), beta_i(0) = r_i (1 - p_d) + 1 - r_i;
- xi (eq. DA_xi): exactly as in the particle tracker (`new_po_messages`);
- belief update: the belief of PO i is the mixture over its association a_i of the predicted Gaussian
  (weight p(a_i = 0) s_i) and of the Kalman posteriors given z_j (weight p(a_i = j)); the existence is the
  mixture's mass (as in `posterior_weights`) and the belief is its moment-matched Gaussian.

`GaussianBeliefs` is the representation `bp.step.bp_step` runs with; `GaussianClassTracker` and
`GaussianMultiClassTracker` are the trackers with it: the same `step / tracks / reset / detach / to`
interface and the same enhancement hook as `ClassTracker`
(`StepContext` with `legacy`, `predicted_estimate`, `detections`, `messages.beta`, `messages.pair_index`,
`xi`, `pair_mask`); gradients flow from the enhanced messages to the updated existence. The moment matching
uses the detached association probabilities, as the particle tracker's resampling does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from typing import Sequence

from nebp_lightning.bp.kalman import birth_gaussian, class_kalman_prediction, kalman_prediction
from nebp_lightning.bp.messages import beta_from_likelihoods, gate, mixture_weights
from nebp_lightning.bp.models import MotionModel
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.bp.noise import generator_on
from nebp_lightning.bp.po_set import _PoFields
from nebp_lightning.bp.tracker import BpClassTracker, MultiClassTracker, as_motion_model
from nebp_lightning.data.frames import ClassDetections


@dataclass
class GaussianPoSet(_PoFields):
    """The POs of one class with Gaussian beliefs: mean [N, d], covariance [N, d, d], the estimate being the
    mean after the update; the other fields those of every PO set (`_PoFields`)."""

    mean: torch.Tensor
    covariance: torch.Tensor


@dataclass
class GaussianMessages:
    """beta [I, J+1] (row-normalised) and pair_index [K, 2] as in `LegacyMessages`, plus what the Kalman
    update needs: missed_detection_share [I], residual [K, 4] z_j - H m_i, and for the POs with gated pairs
    (pair_row [K] names each pair's one) the gain [I', d, 4] and the posterior covariance [I', d, d]. With an
    outlier component (`models.PositionVelocityMeasurement`) each pair's posterior is a two-Gaussian mixture:
    pair_mean [K, d] and pair_covariance [K, d, d] then hold its moment-matched Gaussian (None otherwise)."""

    beta: torch.Tensor
    pair_index: torch.Tensor
    missed_detection_share: torch.Tensor
    residual: torch.Tensor
    pair_row: torch.Tensor
    gain: torch.Tensor
    posterior_covariance: torch.Tensor
    pair_mean: torch.Tensor | None = None
    pair_covariance: torch.Tensor | None = None


def _kalman_component(prior_cov: torch.Tensor, row_var: torch.Tensor, residual: torch.Tensor,
                      pair_row: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(log N(z_j; H m_i, S_i) [K], gain [I', d, 4], posterior covariance [I', d, d]) with R = diag(row_var)."""
    innovation_cov = prior_cov[:, :4, :4] + torch.diag_embed(row_var)  # S_i [I', 4, 4]
    chol = torch.linalg.cholesky_ex(innovation_cov)[0]
    if len(residual):
        # chol[pair_row] and gain[row] below keep LAPACK's column-major layout (index_select would not), which
        # keeps the solves' rounding, and so the submissions, bit for bit what they were
        whitened = torch.linalg.solve_triangular(chol[pair_row], residual[:, :, None], upper=False)[..., 0]
        log_det = torch.log(torch.diagonal(chol, dim1=1, dim2=2)).sum(1)
        log_det_half = torch.index_select(log_det, 0, pair_row)  # log |S_i|^(1/2)
        log_n = -0.5 * (whitened**2).sum(1) - log_det_half - 2.0 * math.log(2.0 * math.pi)
    else:
        log_n = residual.new_zeros(0)
    cross_cov = prior_cov[:, :, :4]  # P_i H^T [I', d, 4]
    gain = torch.cholesky_solve(cross_cov.mT, chol).mT  # P H^T S^-1
    posterior_cov = prior_cov - gain @ cross_cov.mT
    return log_n, gain, 0.5 * (posterior_cov + posterior_cov.mT)


def kalman_messages(mean: torch.Tensor, cov: torch.Tensor, existence: torch.Tensor, z: torch.Tensor,
                    pair_index: torch.Tensor, meas_var: torch.Tensor, log_ratio_const: float | torch.Tensor,
                    detection_prob: float | torch.Tensor, outlier: tuple | None = None) -> GaussianMessages:
    """beta of the gated pairs from N(z_j; H m_i, S_i), S_i = H P_i H^T + R (R = diag(meas_var), [4] or
    per PO [I, 4]), and the Kalman gains. log_ratio_const: log p_d - log mu_FA - log f_FA, a number or one
    per pair [K]; detection_prob: a number or one per PO [I]. Only the POs with gated pairs are factorised.
    outlier: (log_prob [I, 2] = (log(1 - w), log w), outlier_var [I, 4]) of each PO's class: f(z | x) is then
    the scale mixture of `models.PositionVelocityMeasurement`, its integral over the predicted belief the
    mixture of the two components' N(z_j; H m_i, S_i), and each pair's posterior their moment-matched mixture."""
    num_legacy, num_meas = mean.shape[0], z.shape[0]
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    rows, pair_row = torch.unique_consecutive(pi, return_inverse=True)
    residual = torch.index_select(z, 0, pj) - torch.index_select(mean[:, :4], 0, pi)  # [K, 4]
    prior_cov = torch.index_select(cov, 0, rows)

    def row_variances(var):
        return (var if var.dim() == 1 else torch.index_select(var, 0, rows)).expand(len(rows), 4)

    log_n, gain, posterior_cov = _kalman_component(prior_cov, row_variances(meas_var), residual, pair_row)
    pair_mean = pair_cov = None
    if outlier is not None:
        log_prob = torch.index_select(outlier[0], 0, pi)  # [K, 2]
        log_n_out, gain_out, posterior_out = _kalman_component(prior_cov, row_variances(outlier[1]), residual,
                                                               pair_row)
        log_in, log_out = log_prob[:, 0] + log_n, log_prob[:, 1] + log_n_out
        log_n = torch.logaddexp(log_in, log_out)
        share_out = (log_out - log_n).exp()[:, None]  # p(outlier | z_j, a_i = j)
        update_in = (gain[pair_row] @ residual[:, :, None])[..., 0]
        update_out = (gain_out[pair_row] @ residual[:, :, None])[..., 0]
        shift = (1.0 - share_out) * update_in + share_out * update_out
        d_in, d_out = update_in - shift, update_out - shift
        pair_mean = torch.index_select(mean, 0, pi) + shift
        pair_cov = ((1.0 - share_out[:, :, None]) * (posterior_cov[pair_row] + d_in[:, :, None] * d_in[:, None, :])
                    + share_out[:, :, None] * (posterior_out[pair_row] + d_out[:, :, None] * d_out[:, None, :]))
    beta, share = beta_from_likelihoods(existence, log_n + log_ratio_const, pair_index, num_legacy, num_meas,
                                        detection_prob)
    return GaussianMessages(beta, pair_index, share, residual, pair_row, gain, posterior_cov, pair_mean, pair_cov)


def moment_matched_update(legacy: GaussianPoSet, messages: GaussianMessages, p_legacy: torch.Tensor) -> None:
    """Belief update in place: the mixture of `messages.mixture_weights` (existence = its mass), the belief
    its moment-matched Gaussian of {predicted: p(a_i = 0) s_i} + {Kalman posterior given z_j: p(a_i = j)}."""
    pi = messages.pair_index[:, 0]
    legacy.existence, w_missed, w_pair = mixture_weights(p_legacy, messages.pair_index,
                                                         messages.missed_detection_share)
    if len(pi) == 0:  # every PO missed: the belief is the prediction
        legacy.estimate = legacy.mean
        return
    total = w_missed.index_add(0, pi, w_pair).clamp_min(torch.finfo(w_missed.dtype).tiny)
    w_missed, w_pair = w_missed / total, w_pair / torch.index_select(total, 0, pi)
    prior_mean, prior_cov = legacy.mean, legacy.covariance
    row = messages.pair_row
    if messages.pair_mean is None:
        pair_mean = (torch.index_select(prior_mean, 0, pi)
                     + (messages.gain[row] @ messages.residual[:, :, None])[..., 0])  # [K, d]
        pair_cov = torch.index_select(messages.posterior_covariance, 0, row)
    else:
        pair_mean, pair_cov = messages.pair_mean, messages.pair_covariance
    mean = (w_missed[:, None] * prior_mean).index_add(0, pi, w_pair[:, None] * pair_mean)
    dm0 = prior_mean - mean
    dm = pair_mean - torch.index_select(mean, 0, pi)
    cov = w_missed[:, None, None] * (prior_cov + dm0[:, :, None] * dm0[:, None, :])
    cov = cov.index_add(0, pi, w_pair[:, None, None] * (pair_cov + dm[:, :, None] * dm[:, None, :]))
    legacy.mean, legacy.covariance = mean, 0.5 * (cov + cov.mT)
    legacy.estimate = mean


def new_gaussian_pos(detections: ClassDetections, existence: torch.Tensor, gain: torch.Tensor,
                     var: torch.Tensor) -> GaussianPoSet:
    """New POs at the measurements: gain [J], var [J, d] of their birth belief (`table.birth_belief`)."""
    mean, cov = birth_gaussian(detections.z, gain, var)
    return GaussianPoSet(mean=mean, covariance=cov, **GaussianPoSet.new_fields(detections, existence, mean))


class GaussianBeliefs:
    """Gaussian beliefs (module docstring): the steps of `bp.step.bp_step` that depend on the
    representation. motions: the motion model of every class (one layout; their driving noise differs)."""

    generator = None  # nothing is random

    def __init__(self, motions: Sequence[MotionModel]) -> None:
        self.motions = list(motions)
        self._transition: tuple | None = None

    def empty(self, dtype: torch.dtype, device: torch.device) -> GaussianPoSet:
        d = self.motions[0].state_dim
        return GaussianPoSet(mean=torch.zeros(0, d, dtype=dtype, device=device),
                             covariance=torch.zeros(0, d, d, dtype=dtype, device=device),
                             **_PoFields.empty_fields(d, dtype, device))

    def to(self, device: torch.device) -> None:
        self._transition = None
        if self.generator is not None:
            self.generator = generator_on(self.generator, device)

    def reset(self) -> None:
        pass

    def transition(self, dt: float, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(F(dt), Q(dt) of every class [C, d, d]), cached for the last dt (a number)."""
        key = (dt, dtype, device)
        if self._transition is None or self._transition[0] != key:
            f = self.motions[0].transition_matrix(dt, dtype, device)
            q = torch.stack([m.noise_covariance(dt, dtype, device) for m in self.motions])
            self._transition = (key, f, q)
        return self._transition[1], self._transition[2]

    def predict(self, pos: GaussianPoSet, cls: torch.Tensor, dt: float | torch.Tensor, table: ClassTable) -> None:
        """m <- F m, P <- F P F^T + Q of the PO's class; dt a number or one per class row [C] (`bp.scene_batch`)."""
        if isinstance(dt, torch.Tensor):
            pos.mean, pos.covariance = class_kalman_prediction(pos.mean, pos.covariance, self.motions[0], dt, cls,
                                                               table.driving_std)
            return
        f, q = self.transition(dt, pos.mean.dtype, pos.mean.device)
        pos.mean, pos.covariance = kalman_prediction(pos.mean, pos.covariance, f, torch.index_select(q, 0, cls))

    def legacy_messages(self, pos: GaussianPoSet, cls: torch.Tensor, z: torch.Tensor, zcls: torch.Tensor,
                        table: ClassTable) -> tuple[GaussianMessages, torch.Tensor]:
        """(beta and the Kalman gains of the gated pairs, the predicted estimate: the mean)."""
        pair_index = gate(pos.mean[:, :4], torch.diagonal(pos.covariance[:, :4, :4], dim1=1, dim2=2), cls, z, zcls,
                          table)
        pair_cls = torch.index_select(cls, 0, pair_index[:, 0])
        messages = kalman_messages(pos.mean, pos.covariance, pos.existence, z, pair_index,
                                   torch.index_select(table.meas_var, 0, cls),
                                   torch.index_select(table.ratio_const, 0, pair_cls),
                                   torch.index_select(table.detection, 0, cls),
                                   (torch.index_select(table.outlier_log_prob, 0, cls),
                                    torch.index_select(table.outlier_var, 0, cls)) if table.has_outliers else None)
        return messages, pos.mean

    def update(self, pos: GaussianPoSet, messages: GaussianMessages, p_legacy: torch.Tensor, cls: torch.Tensor,
               table: ClassTable, predicted_estimate: torch.Tensor) -> None:
        moment_matched_update(pos, messages, p_legacy)

    def birth(self, detections: ClassDetections, existence: torch.Tensor, zcls: torch.Tensor,
              table: ClassTable) -> GaussianPoSet:
        return new_gaussian_pos(detections, existence, torch.index_select(table.birth_gain, 0, zcls),
                                torch.index_select(table.birth_var, 0, zcls))


class GaussianClassTracker(BpClassTracker):
    """BP tracker for one class with Gaussian beliefs (see the module docstring). `seed` is accepted for
    interface compatibility with `ClassTracker`; nothing is random."""

    def __init__(self, params: ClassParams, motion_model: str | MotionModel = "constant_acceleration",
                 seed: int = 0, dtype: torch.dtype = torch.float64) -> None:
        motion = as_motion_model(motion_model, params)
        super().__init__(params, motion, GaussianBeliefs([motion]), dtype)


class GaussianMultiClassTracker(MultiClassTracker):
    """One `GaussianClassTracker` per class; the interface of `MultiClassTracker`, and like it, all classes
    step as one batched tensor program when no enhancement hook is given (equal to per-class stepping)."""

    def _make(self, params: ClassParams, index: int) -> GaussianClassTracker:
        return GaussianClassTracker(params, self.motion_model, seed=self.seed + index, dtype=self.dtype)

    def _batchable(self, trackers: list) -> bool:
        return len({(type(t.motion), t.motion.state_dim) for t in trackers}) == 1

    def _beliefs(self, trackers: list, generator: torch.Generator) -> GaussianBeliefs:
        beliefs = GaussianBeliefs([t.motion for t in trackers] or [as_motion_model(self.motion_model, ClassParams())])
        beliefs.generator = generator  # unused; kept so that rng_state has the batched stream of every tracker
        return beliefs
