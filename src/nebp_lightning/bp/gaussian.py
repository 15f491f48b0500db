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

from typing import Mapping

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.bp.messages import (beta_from_likelihoods, gate_distance2, gate_pairs, log_likelihood_ratio_constant,
                                        new_po_log_evidence, xi_from_log_evidence)
from nebp_lightning.bp.models import MotionModel
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.tracker import (BpClassTracker, Enhance, MultiClassTracker, Tracks, _PoFields,
                                       update_attributes)
from nebp_lightning.data.frames import ClassDetections


@dataclass
class GaussianPoSet(_PoFields):
    """The POs of one class with Gaussian beliefs: mean [N, d], covariance [N, d, d]; the other fields as in
    `PoSet` (existence, ids, birth_box, size, height, yaw, score, estimate = the mean after the update)."""

    mean: torch.Tensor
    covariance: torch.Tensor
    existence: torch.Tensor
    ids: torch.Tensor
    birth_box: torch.Tensor
    size: torch.Tensor
    height: torch.Tensor
    yaw: torch.Tensor
    score: torch.Tensor
    estimate: torch.Tensor

    @staticmethod
    def empty(state_dim: int, dtype: torch.dtype) -> "GaussianPoSet":
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        return GaussianPoSet(z(0, state_dim), z(0, state_dim, state_dim), z(0), torch.zeros(0, dtype=torch.long),
                             z(0, 3), z(0, 3), z(0), z(0), z(0), z(0, state_dim))


@dataclass
class GaussianMessages:
    """beta [I, J+1] (row-normalised) and pair_index [K, 2] as in `LegacyMessages`, plus what the Kalman
    update needs: missed_detection_share [I], residual [K, 4] z_j - H m_i, gain [I, d, 4] and the posterior
    covariance [I, d, d] (the same for every measurement of a PO)."""

    beta: torch.Tensor
    pair_index: torch.Tensor
    missed_detection_share: torch.Tensor
    residual: torch.Tensor
    gain: torch.Tensor
    posterior_covariance: torch.Tensor


def kalman_messages(mean: torch.Tensor, cov: torch.Tensor, existence: torch.Tensor, z: torch.Tensor,
                    pair_index: torch.Tensor, meas_var: torch.Tensor, log_ratio_const: float | torch.Tensor,
                    detection_prob: float | torch.Tensor) -> GaussianMessages:
    """beta of the gated pairs from N(z_j; H m_i, S_i), S_i = H P_i H^T + R (R = diag(meas_var), [4] or
    per PO [I, 4]), and the Kalman gains. log_ratio_const: log p_d - log mu_FA - log f_FA, a number or one
    per pair [K]; detection_prob: a number or one per PO [I]."""
    num_legacy, num_meas = mean.shape[0], z.shape[0]
    pi, pj = pair_index[:, 0], pair_index[:, 1]
    innovation_cov = cov[:, :4, :4] + torch.diag_embed(meas_var.expand(num_legacy, 4))  # S_i [I, 4, 4]
    residual = z[pj] - mean[pi, :4]  # [K, 4]
    if len(pair_index):
        chol = torch.linalg.cholesky(innovation_cov[pi])
        whitened = torch.linalg.solve_triangular(chol, residual[:, :, None], upper=False)[..., 0]
        log_det_half = torch.log(torch.diagonal(chol, dim1=1, dim2=2)).sum(1)  # log |S_i|^(1/2)
        log_mean_l = -0.5 * (whitened**2).sum(1) - log_det_half - 2.0 * math.log(2.0 * math.pi) + log_ratio_const
    else:
        log_mean_l = residual.new_zeros(0)
    beta, share = beta_from_likelihoods(existence, log_mean_l, pair_index, num_legacy, num_meas, detection_prob)
    if len(pair_index):
        cross_cov = cov[:, :, :4]  # P_i H^T [I, d, 4]
        gain = torch.linalg.solve(innovation_cov, cross_cov.transpose(1, 2)).transpose(1, 2)  # P H^T S^-1
        posterior_cov = cov - gain @ cross_cov.transpose(1, 2)
        posterior_cov = 0.5 * (posterior_cov + posterior_cov.mT)
    else:
        gain = posterior_cov = cov
    return GaussianMessages(beta, pair_index, share, residual, gain, posterior_cov)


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
    pair_mean = prior_mean[pi] + (messages.gain[pi] @ messages.residual[:, :, None])[..., 0]  # [K, d]
    mean = (w_missed[:, None] * prior_mean).index_add(0, pi, w_pair[:, None] * pair_mean)
    dm0 = prior_mean - mean
    dm = pair_mean - mean[pi]
    cov = w_missed[:, None, None] * (prior_cov + dm0[:, :, None] * dm0[:, None, :])
    cov = cov.index_add(0, pi, w_pair[:, None, None] * (messages.posterior_covariance[pi]
                                                        + dm[:, :, None] * dm[:, None, :]))
    legacy.mean, legacy.covariance = mean, 0.5 * (cov + cov.mT)
    legacy.estimate = mean


def birth_belief(params: ClassParams, state_dim: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(velocity gain, variances [d]) of the Gaussian of f_u(x) f(z_j | x) that `sample_birth_particles` samples
    from: mean (z_p, gain z_v, 0), covariance diag(variances)."""
    prior_var, meas_var = params.birth_vel_std**2, params.meas_std_vel**2
    var = [params.meas_std_pos**2] * 2 + [prior_var * meas_var / (prior_var + meas_var)] * 2 \
        + [params.birth_acc_std**2] * (state_dim - 4)
    return torch.tensor(prior_var / (prior_var + meas_var), dtype=dtype), torch.tensor(var, dtype=dtype)


def new_gaussian_pos(detections: ClassDetections, existence: torch.Tensor, gain: torch.Tensor,
                     var: torch.Tensor) -> GaussianPoSet:
    """New POs at the measurements: gain [] or [J], var [d] or [J, d] from `birth_belief`."""
    z, num = detections.z, len(detections)
    mean = torch.zeros(num, var.shape[-1], dtype=z.dtype)
    mean[:, 0:2] = z[:, 0:2]
    mean[:, 2:4] = gain[..., None] * z[:, 2:4] if gain.dim() else gain * z[:, 2:4]
    cov = torch.diag_embed(var.expand(num, var.shape[-1]))
    return GaussianPoSet(mean=mean, covariance=cov, existence=existence, ids=torch.full((num,), -1, dtype=torch.long),
                         birth_box=detections.size.clone(), size=detections.size.clone(),
                         height=detections.height.clone(), yaw=detections.yaw.clone(),
                         score=detections.score.clone(), estimate=mean.clone())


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
        pos.covariance = f @ pos.covariance @ f.T + q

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
    """One `GaussianClassTracker` per class; the interface of `MultiClassTracker`.

    Without enhancement hooks, `step` runs all classes as one batched tensor program: the POs and
    measurements of every class are stacked, per-class parameters are gathered per PO / measurement, the
    gate never pairs different classes, and one data association runs on the block-diagonal beta (BP on
    disconnected factor graphs is BP on each: the same marginals). The per-class trackers keep the state, so
    both paths can be mixed. With hooks (NEBP+) every class steps on its own.
    """

    def _make(self, params: ClassParams, index: int) -> GaussianClassTracker:
        return GaussianClassTracker(params, self.motion_model, seed=self.seed + index, dtype=self.dtype)

    def __post_init__(self) -> None:
        super().__post_init__()
        trackers = list(self.trackers.values())
        values = lambda fn: torch.tensor([fn(t.params) for t in trackers], dtype=self.dtype)  # noqa: E731
        self._survival = values(lambda p: p.survival_prob)
        self._detection = values(lambda p: p.detection_prob)
        self._ratio_const = values(log_likelihood_ratio_constant)
        self._gate2 = values(lambda p: p.gate_sigma**2)
        self._prune = values(lambda p: p.prune_threshold)
        self._xi_const = values(lambda p: new_po_log_evidence(p)[0])
        self._xi_var = values(lambda p: new_po_log_evidence(p)[1])
        self._meas_var = torch.stack([t._meas_var for t in trackers]) if trackers else None
        self._birth_gain = torch.stack([t._birth[0] for t in trackers]) if trackers else None
        self._birth_var = torch.stack([t._birth[1] for t in trackers]) if trackers else None
        params = [t.params for t in trackers]
        self._association = (max((p.num_iterations for p in params), default=1),
                             min((p.tolerance for p in params), default=0.0))
        # One batched program needs one state layout (one motion model for all classes).
        self._batched = len({t.motion.state_dim for t in trackers}) <= 1

    def step(self, detections: Mapping[str, ClassDetections | torch.Tensor], timestamp: float,
             ego_xy=None, enhance: Mapping[str, Enhance] | None = None) -> dict[str, Tracks]:
        trackers = list(self.trackers.values())
        if enhance is not None or not self._batched or not trackers or \
                len({t.last_timestamp for t in trackers}) > 1:
            return super().step(detections, timestamp, ego_xy, enhance)
        self.check_classes(detections)
        dets = [t._inside_roi(t._as_detections(detections[name] if detections.get(name) is not None
                                                  else ClassDetections.empty(self.dtype)), ego_xy)
                for name, t in self.trackers.items()]
        dt = trackers[0].elapsed(timestamp)
        num_classes = len(trackers)
        classes = torch.arange(num_classes)
        pos = GaussianPoSet(*(torch.cat([getattr(t.pos, f) for t in trackers]) for f in GaussianPoSet.__dataclass_fields__))
        cls = torch.repeat_interleave(classes, torch.tensor([len(t.pos) for t in trackers]))
        if dt is not None and len(pos):  # prediction
            f, _ = trackers[0].transition(dt)
            q = torch.stack([t.transition(dt)[1] for t in trackers])
            pos.mean = pos.mean @ f.T
            pos.covariance = f @ pos.covariance @ f.T + q[cls]
            pos.existence = self._survival[cls] * pos.existence
        for t in trackers:
            t.last_timestamp = float(timestamp)

        meas = ClassDetections(*(torch.cat([getattr(d, f) for d in dets]) for f in ("z", "size", "height", "yaw", "score")))
        zcls = torch.repeat_interleave(classes, torch.tensor([len(d) for d in dets]))
        z = meas.z
        if len(pos) and len(z):
            total_var = torch.diagonal(pos.covariance[:, :4, :4], dim1=1, dim2=2) + self._meas_var[cls]
            inside = gate_distance2(pos.mean[:, :4], total_var, z) < self._gate2[cls][:, None]
            pair_index = torch.nonzero(inside & (cls[:, None] == zcls[None, :]))
        else:
            pair_index = torch.zeros(0, 2, dtype=torch.long)
        messages = kalman_messages(pos.mean, pos.covariance, pos.existence, z, pair_index, self._meas_var[cls],
                                   self._ratio_const[cls[pair_index[:, 0]]], self._detection[cls])
        xi = xi_from_log_evidence(z, self._xi_const[zcls], self._xi_var[zcls])
        p_legacy, p_new = association_marginals(messages.beta, xi, *self._association)
        moment_matched_update(pos, messages, p_legacy)
        update_attributes(pos, meas, p_legacy)

        keep = torch.nonzero(pos.existence.detach() >= self._prune[cls]).squeeze(1)
        existence = p_new * (xi - 1.0) / xi
        born = torch.nonzero(existence.detach() >= self._prune[zcls]).squeeze(1)
        new = new_gaussian_pos(meas.select(born), existence[born], self._birth_gain[zcls[born]],
                               self._birth_var[zcls[born]])
        merged, merged_cls = pos.select_cat(keep, new), torch.cat([cls[keep], zcls[born]])
        order = torch.argsort(merged_cls, stable=True)
        merged = merged.select(order)
        bounds = torch.cumsum(torch.bincount(merged_cls, minlength=num_classes), 0).tolist()
        start, out = 0, {}
        for (name, t), end in zip(self.trackers.items(), bounds):
            t.pos = merged.select(slice(start, end))
            t.name_new_pos(t.pos)
            start = end
            out[name] = t.tracks()
        return out
