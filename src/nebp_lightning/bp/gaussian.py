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

Same `step / tracks / reset / detach` interface and the same enhancement hook as `ClassTracker`
(`StepContext` with `legacy`, `predicted_estimate`, `detections`, `messages.beta`, `messages.pair_index`,
`xi`, `pair_mask`); gradients flow from the enhanced messages to the updated existence. The moment matching
uses the detached association probabilities, as the particle tracker's resampling does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from nebp_lightning.bp.messages import beta_from_likelihoods, gate_pairs, log_likelihood_ratio_constant
from nebp_lightning.bp.models import MotionModel
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.particles import birth_belief
from nebp_lightning.bp.tracker import BpClassTracker, MultiClassTracker, _PoFields
from nebp_lightning.data.frames import ClassDetections


@dataclass
class GaussianPoSet(_PoFields):
    """The POs of one class with Gaussian beliefs: mean [N, d], covariance [N, d, d], the estimate being the
    mean after the update; the other fields those of every PO set (`_PoFields`)."""

    mean: torch.Tensor
    covariance: torch.Tensor

    @staticmethod
    def empty(state_dim: int, dtype: torch.dtype) -> "GaussianPoSet":
        return GaussianPoSet(mean=torch.zeros(0, state_dim, dtype=dtype),
                             covariance=torch.zeros(0, state_dim, state_dim, dtype=dtype),
                             **_PoFields.empty_fields(state_dim, dtype))


@dataclass
class GaussianMessages:
    """beta [I, J+1] (row-normalised) and pair_index [K, 2] as in `LegacyMessages`, plus what the Kalman
    update needs: missed_detection_share [I], residual [K, 4] z_j - H m_i, and for the POs with gated pairs
    (pair_row [K] names each pair's one) the gain [I', d, 4] and the posterior covariance [I', d, d]."""

    beta: torch.Tensor
    pair_index: torch.Tensor
    missed_detection_share: torch.Tensor
    residual: torch.Tensor
    pair_row: torch.Tensor
    gain: torch.Tensor
    posterior_covariance: torch.Tensor


def kalman_messages(mean: torch.Tensor, cov: torch.Tensor, existence: torch.Tensor, z: torch.Tensor,
                    pair_index: torch.Tensor, meas_var: torch.Tensor, log_ratio_const: float | torch.Tensor,
                    detection_prob: float | torch.Tensor) -> GaussianMessages:
    """beta of the gated pairs from N(z_j; H m_i, S_i), S_i = H P_i H^T + R (R = diag(meas_var), [4] or
    per PO [I, 4]), and the Kalman gains. log_ratio_const: log p_d - log mu_FA - log f_FA, a number or one
    per pair [K]; detection_prob: a number or one per PO [I]. Only the POs with gated pairs are factorised."""
    num_legacy, num_meas = mean.shape[0], z.shape[0]
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    rows, pair_row = torch.unique_consecutive(pi, return_inverse=True)
    residual = z[pj] - mean[pi, :4]  # [K, 4]
    prior_cov = cov[rows]
    row_var = meas_var if meas_var.dim() == 1 else meas_var[rows]
    innovation_cov = prior_cov[:, :4, :4] + torch.diag_embed(row_var.expand(len(rows), 4))  # S_i [I', 4, 4]
    chol = torch.linalg.cholesky_ex(innovation_cov)[0]
    if len(pair_index):
        whitened = torch.linalg.solve_triangular(chol[pair_row], residual[:, :, None], upper=False)[..., 0]
        log_det_half = torch.log(torch.diagonal(chol, dim1=1, dim2=2)).sum(1)[pair_row]  # log |S_i|^(1/2)
        log_mean_l = -0.5 * (whitened**2).sum(1) - log_det_half - 2.0 * math.log(2.0 * math.pi) + log_ratio_const
    else:
        log_mean_l = residual.new_zeros(0)
    beta, share = beta_from_likelihoods(existence, log_mean_l, pair_index, num_legacy, num_meas, detection_prob)
    cross_cov = prior_cov[:, :, :4]  # P_i H^T [I', d, 4]
    gain = torch.cholesky_solve(cross_cov.mT, chol).mT  # P H^T S^-1
    posterior_cov = prior_cov - gain @ cross_cov.mT
    return GaussianMessages(beta, pair_index, share, residual, pair_row, gain, 0.5 * (posterior_cov + posterior_cov.mT))


def moment_matched_update(legacy: GaussianPoSet, messages: GaussianMessages, p_legacy: torch.Tensor) -> None:
    """Belief update in place: existence = the mixture's mass (as `posterior_weights`), belief = the
    moment-matched Gaussian of {predicted: p(a_i = 0) s_i} + {Kalman posterior given z_j: p(a_i = j)}."""
    pi, pj = messages.pair_index[:, 0], messages.pair_index[:, 1]
    missed = p_legacy[:, 0] * messages.missed_detection_share
    legacy.existence = missed + p_legacy[:, 1:].sum(1)
    if len(pi) == 0:  # every PO missed: the belief is the prediction
        legacy.estimate = legacy.mean
        return
    w_missed = missed.detach()
    w_pair = p_legacy[pi, pj + 1].detach()
    total = w_missed.index_add(0, pi, w_pair).clamp_min(torch.finfo(w_missed.dtype).tiny)
    w_missed, w_pair = w_missed / total, w_pair / total[pi]
    prior_mean, prior_cov = legacy.mean, legacy.covariance
    row = messages.pair_row
    pair_mean = prior_mean[pi] + (messages.gain[row] @ messages.residual[:, :, None])[..., 0]  # [K, d]
    mean = (w_missed[:, None] * prior_mean).index_add(0, pi, w_pair[:, None] * pair_mean)
    dm0 = prior_mean - mean
    dm = pair_mean - mean[pi]
    cov = w_missed[:, None, None] * (prior_cov + dm0[:, :, None] * dm0[:, None, :])
    cov = cov.index_add(0, pi, w_pair[:, None, None] * (messages.posterior_covariance[row]
                                                        + dm[:, :, None] * dm[:, None, :]))
    legacy.mean, legacy.covariance = mean, 0.5 * (cov + cov.mT)
    legacy.estimate = mean


def predict_covariance(cov: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """F P F^T for symmetric P [N, d, d] as two plain matrix products: Y = P F^T, F P F^T = Y^T F^T (P = P^T).
    A broadcast F @ P is a batched product of N small matrices, 2x slower (measured at N ~ 100)."""
    num, dim = cov.shape[0], cov.shape[1]
    y = (cov.reshape(-1, dim) @ f.T).reshape(num, dim, dim)
    return (y.mT.reshape(-1, dim) @ f.T).reshape(num, dim, dim)


def new_gaussian_pos(detections: ClassDetections, existence: torch.Tensor, gain: torch.Tensor,
                     var: torch.Tensor) -> GaussianPoSet:
    """New POs at the measurements: gain [] or [J], var [d] or [J, d] from `birth_belief`."""
    z, num = detections.z, len(detections)
    mean = torch.zeros(num, var.shape[-1], dtype=z.dtype)
    mean[:, 0:2] = z[:, 0:2]
    mean[:, 2:4] = gain[..., None] * z[:, 2:4] if gain.dim() else gain * z[:, 2:4]
    cov = torch.diag_embed(var.expand(num, var.shape[-1]))
    return GaussianPoSet(mean=mean, covariance=cov, **GaussianPoSet.new_fields(detections, existence, mean.clone()))


class GaussianClassTracker(BpClassTracker):
    """BP tracker for one class with Gaussian beliefs (see the module docstring). `seed` is accepted for
    interface compatibility with `ClassTracker`; nothing is random."""

    def __init__(self, params: ClassParams, motion_model: str | MotionModel = "constant_acceleration",
                 seed: int = 0, dtype: torch.dtype = torch.float64) -> None:
        super().__init__(params, motion_model, dtype)
        self._meas_var = self.measurement.std(dtype) ** 2
        self._birth = birth_belief(params, self.motion.state_dim, dtype)
        self._transition: tuple[float, torch.Tensor, torch.Tensor] | None = None
        self.reset()

    def _empty(self) -> GaussianPoSet:
        return GaussianPoSet.empty(self.motion.state_dim, self.dtype)

    def transition(self, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(F(dt), Q(dt)), cached for the last dt."""
        if self._transition is None or self._transition[0] != dt:
            self._transition = (dt, self.motion.transition_matrix(dt, self.dtype),
                                self.motion.noise_covariance(dt, self.dtype))
        return self._transition[1], self._transition[2]

    def _predict_beliefs(self, dt: float) -> None:
        f, q = self.transition(dt)
        pos = self.pos
        pos.mean = pos.mean @ f.T
        pos.covariance = predict_covariance(pos.covariance, f) + q

    def _legacy_messages(self, z: torch.Tensor) -> tuple[GaussianMessages, torch.Tensor]:
        params, legacy = self.params, self.pos
        if len(legacy) and z.shape[0]:
            pair_index = gate_pairs(legacy.mean[:, :4], torch.diagonal(legacy.covariance[:, :4, :4], dim1=1, dim2=2),
                                    z, self.measurement, params.gate_sigma)
        else:
            pair_index = torch.zeros(0, 2, dtype=torch.long)
        messages = kalman_messages(legacy.mean, legacy.covariance, legacy.existence, z, pair_index, self._meas_var,
                                   log_likelihood_ratio_constant(params), params.detection_prob)
        return messages, legacy.mean

    def _update_legacy(self, legacy: GaussianPoSet, messages: GaussianMessages, p_legacy: torch.Tensor) -> None:
        moment_matched_update(legacy, messages, p_legacy)

    def _new_pos(self, detections: ClassDetections, existence: torch.Tensor) -> GaussianPoSet:
        return new_gaussian_pos(detections, existence, *self._birth)
class GaussianMultiClassTracker(MultiClassTracker):
    """One `GaussianClassTracker` per class; the interface of `MultiClassTracker`, and like it, all classes
    step as one batched tensor program when no enhancement hook is given (equal to per-class stepping)."""

    def _make(self, params: ClassParams, index: int) -> GaussianClassTracker:
        return GaussianClassTracker(params, self.motion_model, seed=self.seed + index, dtype=self.dtype)

    def _batchable(self, trackers: list) -> bool:
        return len({(type(t.motion), t.motion.state_dim) for t in trackers}) == 1

    def _batch_predict(self, pos: GaussianPoSet, cls: torch.Tensor, dt: float) -> None:
        trackers = list(self.trackers.values())
        f, _ = trackers[0].transition(dt)
        q = torch.stack([t.transition(dt)[1] for t in trackers])
        pos.mean = pos.mean @ f.T
        pos.covariance = predict_covariance(pos.covariance, f) + q[cls]

    def _batch_messages(self, pos: GaussianPoSet, cls: torch.Tensor, z: torch.Tensor, zcls: torch.Tensor
                        ) -> GaussianMessages:
        table = self._table
        pair_index = self._batch_pairs(pos.mean[:, :4], torch.diagonal(pos.covariance[:, :4, :4], dim1=1, dim2=2),
                                       cls, z, zcls)
        return kalman_messages(pos.mean, pos.covariance, pos.existence, z, pair_index, table["meas_var"][cls],
                               table["ratio_const"][cls[pair_index[:, 0]]], table["detection"][cls])

    def _batch_update(self, pos: GaussianPoSet, messages: GaussianMessages, p_legacy: torch.Tensor,
                      cls: torch.Tensor) -> None:
        moment_matched_update(pos, messages, p_legacy)

    def _batch_new(self, detections: ClassDetections, existence: torch.Tensor, zcls: torch.Tensor) -> GaussianPoSet:
        return new_gaussian_pos(detections, existence, self._table["birth_gain"][zcls], self._table["birth_var"][zcls])
