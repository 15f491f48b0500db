"""The particle-based BP multiobject tracker (paper Sec. II and III-A; bp-mot.md, "One time step").

`ClassTracker` tracks one class: prediction, legacy-PO messages beta and new-PO messages xi, iterative data
association, belief update, resampling, new-PO creation, pruning (T_pru), declaration (T_dec), MMSE
estimates and persistent identities. `MultiClassTracker` runs one per tracking class.

The NEBP+ networks plug in between the messages and the data association: `step(..., enhance=fn)` calls
`fn(context) -> (beta, xi)` with a `StepContext`; gradients flow from the returned messages through every
data-association iteration into the updated existence probabilities. Resampling, pruning and declaration
are outside the gradient path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Mapping

import torch

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.bp.messages import (LegacyMessages, beta_from_likelihoods, centred_measurements,
                                        gate_distance2, legacy_messages, log_likelihood_ratio_constant,
                                        new_po_log_evidence, new_po_messages, pair_log_likelihood,
                                        particle_pair_messages, predicted_moments, xi_from_log_evidence)
from nebp_lightning.bp.memory import reuse_freed_memory
from nebp_lightning.bp.models import MotionModel, PositionVelocityMeasurement, make_motion_model
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.particles import (birth_belief, mmse, posterior_weights, rejuvenate_degenerate,
                                         sample_birth_particles, sample_gaussian_births, systematic_resample)
from nebp_lightning.bp.score import (apply_score_likelihood, batched_score_log_ratio, log_ratio_rows,
                                     score_log_ratio, uses_score)
from nebp_lightning.data.frames import ClassDetections


@dataclass
class _PoFields:
    """What every PO set has besides its belief representation: existence [N] (may carry gradients),
    identities [N], the box stored at birth [N, 3] (box feature of the affinity network), the attributes of
    the detection that last updated the PO (size, height, yaw, score: what a submitted box shows), the
    estimate [N, d] of the last update (a PO's BEV patch is taken there, paper eq. (D1)) and misses [N], the
    number of consecutive steps since a detection last updated the PO (0 in a step that updates it; what
    the output policy decays a coasted PO's score by). Generic length / select / concatenate over all the
    tensor fields of a PO-set dataclass."""

    existence: torch.Tensor
    ids: torch.Tensor
    birth_box: torch.Tensor
    size: torch.Tensor
    height: torch.Tensor
    yaw: torch.Tensor
    score: torch.Tensor
    estimate: torch.Tensor
    misses: torch.Tensor

    @staticmethod
    def empty_fields(state_dim: int, dtype: torch.dtype) -> dict[str, torch.Tensor]:
        """These fields for zero POs."""
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        return dict(existence=z(0), ids=torch.zeros(0, dtype=torch.long), birth_box=z(0, 3), size=z(0, 3),
                    height=z(0), yaw=z(0), score=z(0), estimate=z(0, state_dim),
                    misses=torch.zeros(0, dtype=torch.long))

    @staticmethod
    def new_fields(detections: ClassDetections, existence: torch.Tensor, estimate: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
        """These fields for POs born at `detections` (identity -1 until named)."""
        return dict(existence=existence, ids=torch.full((len(detections),), -1, dtype=torch.long),
                    birth_box=detections.size.clone(), size=detections.size.clone(), height=detections.height.clone(),
                    yaw=detections.yaw.clone(), score=detections.score.clone(), estimate=estimate,
                    misses=torch.zeros(len(detections), dtype=torch.long))

    def __len__(self) -> int:
        return int(self.existence.shape[0])

    def select(self, index: torch.Tensor | slice):
        """The POs picked by an index tensor, a boolean mask or a slice, every field copied (a slice: viewed)."""
        if isinstance(index, slice):
            return type(self)(*(getattr(self, f)[index] for f in self.__dataclass_fields__))
        if index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        return type(self)(*(torch.index_select(getattr(self, f), 0, index) for f in self.__dataclass_fields__))

    @classmethod
    def cat(cls, a, b):
        return cls(*(torch.cat([getattr(a, f), getattr(b, f)]) for f in a.__dataclass_fields__))

    def select_cat(self, keep: torch.Tensor, new):
        """self.select(keep) followed by cat with new, copying every field once (particles are large)."""
        out = []
        for f in self.__dataclass_fields__:
            a, b = getattr(self, f), getattr(new, f)
            if a.requires_grad or b.requires_grad or a.numel() < 2**16:  # small: fewer operations win
                out.append(torch.cat([torch.index_select(a, 0, keep), b]))
                continue
            value = a.new_empty((len(keep) + b.shape[0], *a.shape[1:]))
            torch.index_select(a, 0, keep, out=value[: len(keep)])
            value[len(keep):] = b
            out.append(value)
        return type(self)(*out)


@dataclass
class PoSet(_PoFields):
    """The POs of one class with particle beliefs: particles [N, d, P] (component-major, equal weights), the
    estimate being their MMSE estimate; the other fields those of every PO set (`_PoFields`)."""

    particles: torch.Tensor

    @staticmethod
    def empty(num_particles: int, state_dim: int, dtype: torch.dtype,
              particle_dtype: torch.dtype | None = None) -> "PoSet":
        return PoSet(particles=torch.zeros(0, state_dim, num_particles, dtype=particle_dtype or dtype),
                     **_PoFields.empty_fields(state_dim, dtype))


@dataclass
class Tracks:
    """What the tracker reports after a step: every kept PO, with `declared` = existence > T_dec and `misses`
    the consecutive steps since a detection last updated it."""

    ids: torch.Tensor
    state: torch.Tensor
    existence: torch.Tensor
    declared: torch.Tensor
    size: torch.Tensor
    height: torch.Tensor
    yaw: torch.Tensor
    score: torch.Tensor
    misses: torch.Tensor

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def only_declared(self) -> "Tracks":
        return Tracks(*(getattr(self, f)[self.declared] for f in self.__dataclass_fields__))


@dataclass
class StepContext:
    """What an enhancement hook sees: the predicted legacy POs, the measurements inside the ROI, the BP
    messages beta (row-normalised, the paper's beta_hat) with their gated pairs, and xi."""

    legacy: PoSet
    predicted_estimate: torch.Tensor
    detections: ClassDetections
    messages: LegacyMessages
    xi: torch.Tensor
    pair_mask: torch.Tensor


Enhance = Callable[[StepContext], "tuple[torch.Tensor, torch.Tensor]"]


def update_attributes(legacy, detections: ClassDetections, p_legacy: torch.Tensor) -> None:
    """A PO whose most probable association is a measurement takes that detection's size, height, yaw, score
    and its misses restart at 0; every other PO counts one more miss."""
    if not len(legacy):
        return
    if not len(detections):
        legacy.misses = legacy.misses + 1
        return
    best_prob, best = p_legacy[:, 1:].detach().max(1)
    updated = best_prob > p_legacy[:, 0].detach()
    legacy.misses = torch.where(updated, 0, legacy.misses + 1)
    if bool(updated.any()):
        for name in ("size", "height", "yaw", "score"):
            value = getattr(detections, name)[best]
            current = getattr(legacy, name)
            mask = updated.view(-1, *([1] * (value.dim() - 1)))
            setattr(legacy, name, torch.where(mask, value, current))


class BpClassTracker:
    """What both belief backends share for one class: ROI, prediction step, messages, enhancement hook, data
    association, attribute update, new POs, pruning, identities. A backend supplies the belief
    representation: `_empty`, `_predict_beliefs`, `_legacy_messages`, `_update_legacy`, `_new_pos`."""

    def __init__(self, params: ClassParams, motion_model: str | MotionModel = "constant_acceleration",
                 dtype: torch.dtype = torch.float64) -> None:
        self.params = params
        self.motion = motion_model if isinstance(motion_model, MotionModel) else \
            make_motion_model(motion_model, params.driving_noise_std)
        self.measurement = PositionVelocityMeasurement(params.meas_std_pos, params.meas_std_vel)
        self.dtype = dtype

    @property
    def pos(self):
        """The POs of this class. After a batched `MultiClassTracker` step they live in its joint state and
        are copied out on first access."""
        if self._pos is None:
            self._pos = self._from_joint()
            self._from_joint = None
        return self._pos

    @pos.setter
    def pos(self, value) -> None:
        self._pos, self._from_joint = value, None

    def reset(self) -> None:
        self.pos = self._empty()
        self.last_timestamp: float | None = None
        self.next_id = 0

    def detach(self) -> None:
        """Cut the gradient history of the beliefs (truncated backpropagation between windows)."""
        self.pos.existence = self.pos.existence.detach()

    def predict(self, dt: float) -> None:
        """Prediction (paper eq. for alpha): beliefs through the motion model, r <- p_s r."""
        if len(self.pos) == 0:
            return
        self._predict_beliefs(dt)
        self.pos.existence = self.params.survival_prob * self.pos.existence

    def elapsed(self, timestamp: float) -> float | None:
        """Seconds since the last step (None for the first); timestamps must increase."""
        if self.last_timestamp is None:
            return None
        dt = float(timestamp) - self.last_timestamp
        if dt <= 0.0:
            raise ValueError(f"timestamps must increase: got {timestamp} after {self.last_timestamp}")
        return dt

    def _inside_roi(self, detections: ClassDetections, ego_xy) -> ClassDetections:
        if ego_xy is None or len(detections) == 0:
            return detections
        inside = detections.roi_mask(ego_xy, self.params.roi_half_width)
        return detections if bool(inside.all()) else detections.select(inside)

    def _as_detections(self, detections: ClassDetections | torch.Tensor, check_finite: bool = True) -> ClassDetections:
        if isinstance(detections, torch.Tensor):
            detections = ClassDetections.from_z(detections)
        z = detections.z
        if z.dim() != 2 or z.shape[1] != 4:
            raise ValueError(f"measurements must be [J, 4] (x, y, vx, vy), got shape {tuple(z.shape)}")
        if check_finite and not torch.isfinite(z).all():
            raise ValueError("measurements contain NaN or inf")
        if z.dtype != self.dtype:
            detections = ClassDetections(**{k: (v.to(self.dtype) if v is not None and v.is_floating_point() else v)
                                            for k, v in vars(detections).items()})
        return detections

    def step(self, detections: ClassDetections | torch.Tensor, timestamp: float,
             ego_xy: tuple[float, float] | torch.Tensor | None = None, enhance: Enhance | None = None) -> Tracks:
        """One time step with the detections of this class (inside the ROI around ego_xy, when given)."""
        params = self.params
        detections = self._inside_roi(self._as_detections(detections), ego_xy)
        dt = self.elapsed(timestamp)
        if dt is not None:
            self.predict(dt)
        self.last_timestamp = float(timestamp)

        z = detections.z
        legacy = self.pos
        messages, predicted_estimate = self._legacy_messages(z)
        xi = new_po_messages(z, params)
        if params.score_log_ratio:
            messages.beta, xi = apply_score_likelihood(messages.beta, xi,
                                                       score_log_ratio(detections.score, params.score_log_ratio))
        beta = messages.beta
        if enhance is not None and len(legacy) and len(detections):
            pair_mask = torch.zeros(len(legacy), len(detections), dtype=torch.bool)
            pair_mask[messages.pair_index[:, 0], messages.pair_index[:, 1]] = True
            context = StepContext(legacy, predicted_estimate, detections, messages, xi, pair_mask)
            beta, xi = enhance(context)
        elif enhance is not None and len(detections):
            context = StepContext(legacy, predicted_estimate, detections, messages, xi,
                                  torch.zeros(0, len(detections), dtype=torch.bool))
            _, xi = enhance(context)
        p_legacy, p_new = association_marginals(beta, xi, params.num_iterations, params.tolerance)
        self.last_association = p_legacy
        self.pos = self._update(legacy, messages, p_legacy, p_new, xi, detections)
        return self.tracks()

    def _update(self, legacy, messages, p_legacy: torch.Tensor, p_new: torch.Tensor, xi: torch.Tensor,
                detections: ClassDetections):
        params = self.params
        self._update_legacy(legacy, messages, p_legacy)
        update_attributes(legacy, detections, p_legacy)
        keep = torch.nonzero(legacy.existence.detach() >= params.prune_threshold).squeeze(1)

        # New POs (one per measurement): r_j = p(b_j = 0) (xi_j - 1) / xi_j, i.e. C_j / (1 + C_j + sum_i mu_ij).
        # Pruned before their beliefs are drawn: a PO below T_pru never gets particles.
        existence = p_new * (xi - 1.0) / xi
        born = torch.nonzero(existence.detach() >= params.prune_threshold).squeeze(1)
        if len(born):
            legacy = legacy.select_cat(keep, self._new_pos(detections.select(born), existence[born]))
        elif len(keep) < len(legacy):
            legacy = legacy.select(keep)
        self.name_new_pos(legacy)
        return legacy

    def name_new_pos(self, pos) -> None:
        """Give the POs born in this step (id -1) the next identities of this class, in order."""
        unnamed = pos.ids < 0
        count = int(unnamed.sum())
        if count:
            pos.ids = pos.ids.clone()
            pos.ids[unnamed] = torch.arange(self.next_id, self.next_id + count)
            self.next_id += count

    def tracks(self) -> Tracks:
        pos = self.pos
        return Tracks(ids=pos.ids, state=pos.estimate, existence=pos.existence,
                      declared=pos.existence.detach() > self.params.declare_threshold, size=pos.size,
                      height=pos.height, yaw=pos.yaw, score=pos.score, misses=pos.misses)

    # The belief representation (one backend each).
    def _empty(self):
        raise NotImplementedError

    def _predict_beliefs(self, dt: float) -> None:
        raise NotImplementedError

    def _legacy_messages(self, z: torch.Tensor):
        """(messages with .beta [I, J+1] and .pair_index [K, 2], predicted MMSE estimate [I, d])."""
        raise NotImplementedError

    def _update_legacy(self, legacy, messages, p_legacy: torch.Tensor) -> None:
        """Belief update of the legacy POs in place: existence, belief, estimate."""
        raise NotImplementedError

    def _new_pos(self, detections: ClassDetections, existence: torch.Tensor):
        raise NotImplementedError


class ClassTracker(BpClassTracker):
    """Particle-based BP tracker for one class. Construct, feed frames with `step`, read `tracks()`.

    Particles are stored in `particle_dtype` (float32 by default: the random numbers, the prediction and
    the resampling dominate the run time and are several times faster in float32; positions are kept to
    ~1e-4 m at 2 km from the origin, far below any measurement noise). Means, messages, existence and
    the association are computed in `dtype` (float64).

    >>> tracker = ClassTracker(ClassParams(num_particles=500))
    >>> tracks = tracker.step(torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=torch.float64), timestamp=0.0)
    """

    def __init__(self, params: ClassParams, motion_model: str | MotionModel = "constant_acceleration",
                 seed: int = 0, dtype: torch.dtype = torch.float64,
                 particle_dtype: torch.dtype = torch.float32) -> None:
        super().__init__(params, motion_model, dtype)
        reuse_freed_memory()  # see bp/memory.py: large per-frame tensors without page faults
        self.particle_dtype = particle_dtype
        self.generator = torch.Generator().manual_seed(seed)
        self.reset()

    def _empty(self) -> PoSet:
        return PoSet.empty(self.params.num_particles, self.motion.state_dim, self.dtype, self.particle_dtype)

    def _predict_beliefs(self, dt: float) -> None:
        self.pos.particles = self.motion.predict_particles(self.pos.particles, dt, self.generator)

    def _legacy_messages(self, z: torch.Tensor) -> tuple[LegacyMessages, torch.Tensor]:
        legacy = self.pos
        self._predicted_estimate = mmse(legacy.particles, self.dtype)
        messages = legacy_messages(legacy.particles, legacy.existence, z, self.params, self.measurement,
                                   self._predicted_estimate[:, :4])
        return messages, self._predicted_estimate

    def _update_legacy(self, legacy: PoSet, messages: LegacyMessages, p_legacy: torch.Tensor) -> None:
        particle_update(legacy, messages, p_legacy, self._predicted_estimate, self.generator,
                        self.params.rejuvenation_ess)

    def _new_pos(self, detections: ClassDetections, existence: torch.Tensor) -> PoSet:
        born = sample_birth_particles(detections.z, self.params, self.motion, self.params.num_particles,
                                      self.generator, self.particle_dtype)
        return new_particle_pos(detections, existence, born, self.dtype)


def particle_update(legacy: PoSet, messages: LegacyMessages, p_legacy: torch.Tensor, predicted_estimate: torch.Tensor,
                    generator: torch.Generator | None, rejuvenation_ess: float | torch.Tensor = 0.0) -> None:
    """Belief update of legacy POs in place: existence and weights (`posterior_weights`), resampling, the
    redraw of degenerate POs (`rejuvenate_degenerate`, rejuvenation_ess a number or one per PO), MMSE."""
    existence, touched, weights = posterior_weights(messages.shape, messages.pair_index, p_legacy,
                                                    messages.missed_detection_share)
    legacy.existence = existence
    # A PO without gated pairs keeps equal weights, and systematic resampling of equal weights is the
    # identity: only the POs with gated pairs are resampled (and their MMSE estimates recomputed).
    estimate = predicted_estimate
    if len(touched):
        before = torch.index_select(legacy.particles, 0, touched)
        resampled = systematic_resample(before, weights, generator)
        if torch.is_tensor(rejuvenation_ess) or rejuvenation_ess > 0.0:
            ess = rejuvenation_ess[touched] if torch.is_tensor(rejuvenation_ess) else rejuvenation_ess
            rejuvenate_degenerate(resampled, before, weights, ess, generator)
        # In place: a PO set's particles are its own tensor (every select / cat / birth copies).
        legacy.particles.index_copy_(0, touched, resampled)
        estimate = estimate.clone()
        estimate[touched] = mmse(resampled, estimate.dtype)
    legacy.estimate = estimate


def new_particle_pos(detections: ClassDetections, existence: torch.Tensor, particles: torch.Tensor,
                     dtype: torch.dtype) -> PoSet:
    """New POs (identity -1 until named) with the given birth particles [J, d, P]."""
    return PoSet(particles=particles, **PoSet.new_fields(detections, existence, mmse(particles, dtype)))


@dataclass
class MultiClassTracker:
    """One `ClassTracker` per class. `step` takes {class: detections} of one frame.

    Without enhancement hooks, `step` runs all classes as one batched tensor program: the POs and
    measurements of every class are stacked, per-class parameters are gathered per PO / measurement, the
    gate never pairs different classes, and one data association runs on the block-diagonal beta (BP on
    disconnected factor graphs is BP on each: the same marginals). Between batched steps the stacked state
    is kept (see "the batched step" below); a class tracker's `pos` is copied out of it when read, so both
    paths can be mixed; with hooks (NEBP+) every class steps on its own. The batched particle path
    draws from one random stream (seeded with `seed`), so its Monte Carlo noise differs from the per-class one.
    """

    params: Mapping[str, ClassParams]
    motion_model: str = "constant_acceleration"
    seed: int = 0
    dtype: torch.dtype = torch.float64
    trackers: dict[str, BpClassTracker] = field(init=False)

    def __post_init__(self) -> None:
        self._joint = None
        self.trackers = {name: self._make(p, k) for k, (name, p) in enumerate(self.params.items())}
        trackers = list(self.trackers.values())
        per_class = lambda fn: torch.tensor([fn(t) for t in trackers], dtype=self.dtype)  # noqa: E731
        self._table = {
            "survival": per_class(lambda t: t.params.survival_prob),
            "detection": per_class(lambda t: t.params.detection_prob),
            "ratio_const": per_class(lambda t: log_likelihood_ratio_constant(t.params)),
            "gate2": per_class(lambda t: t.params.gate_sigma**2),
            "prune": per_class(lambda t: t.params.prune_threshold),
            "declare": per_class(lambda t: t.params.declare_threshold),
            "rejuvenation_ess": per_class(lambda t: t.params.rejuvenation_ess),
            "roi": per_class(lambda t: t.params.roi_half_width),
            "xi_const": per_class(lambda t: new_po_log_evidence(t.params)[0]),
            "xi_var": per_class(lambda t: new_po_log_evidence(t.params)[1]),
            "driving_std": per_class(lambda t: t.motion.driving_noise_std),
            "meas_std": torch.stack([t.measurement.std(self.dtype) for t in trackers]) if trackers else None,
            "meas_var": torch.stack([t.measurement.std(self.dtype) ** 2 for t in trackers]) if trackers else None,
            "log_normaliser": per_class(lambda t: t.measurement.log_normaliser()),
            "score_log_ratio": (log_ratio_rows([t.params.score_log_ratio for t in trackers], self.dtype)
                                if uses_score([t.params.score_log_ratio for t in trackers]) else None),
        }
        births = [birth_belief(t.params, t.motion.state_dim, self.dtype) for t in trackers]
        if trackers and len({t.motion.state_dim for t in trackers}) == 1:
            self._table["birth_gain"] = torch.stack([b[0] for b in births])
            self._table["birth_var"] = torch.stack([b[1] for b in births])
        params = [t.params for t in trackers]
        self._association = (max((p.num_iterations for p in params), default=1),
                             min((p.tolerance for p in params), default=0.0))
        self._batched = bool(trackers) and self._batchable(trackers)
        self.generator = torch.Generator().manual_seed(self.seed)

    def _batchable(self, trackers: list) -> bool:
        """One batched program needs one belief layout: same motion model and particles for every class."""
        return (len({(type(t.motion), t.motion.state_dim) for t in trackers}) == 1
                and len({t.params.num_particles for t in trackers}) == 1
                and len({t.particle_dtype for t in trackers}) == 1)

    def _make(self, params: ClassParams, index: int) -> BpClassTracker:
        return ClassTracker(params, self.motion_model, seed=self.seed + index, dtype=self.dtype)

    def reset(self) -> None:
        self._joint = None
        for tracker in self.trackers.values():
            tracker.reset()

    def _generators(self) -> list[torch.Generator]:
        return [self.generator] + [t.generator for t in self.trackers.values() if hasattr(t, "generator")]

    def rng_state(self) -> list[torch.Tensor]:
        """The states of every random stream (the batched one, then each class's), e.g. for a checkpoint:
        `reset()` keeps the streams going, so a resumed training run restores them with `set_rng_state`."""
        return [g.get_state() for g in self._generators()]

    def set_rng_state(self, states: list[torch.Tensor]) -> None:
        generators = self._generators()
        if len(states) != len(generators):
            raise ValueError(f"set_rng_state: {len(states)} states for {len(generators)} random streams")
        for generator, state in zip(generators, states):
            generator.set_state(state)

    def detach(self) -> None:
        if self._joint_valid():
            self._joint[0].existence = self._joint[0].existence.detach()
        for tracker in self.trackers.values():
            if tracker._pos is not None:
                tracker.detach()

    def check_classes(self, detections: Mapping) -> None:
        unknown = sorted(set(detections) - set(self.trackers))
        if unknown:
            raise ValueError(f"detections of unknown class(es) {unknown}; tracked: {sorted(self.trackers)}")

    def step(self, detections: Mapping[str, ClassDetections | torch.Tensor], timestamp: float,
             ego_xy=None, enhance: Mapping[str, Enhance] | None = None) -> dict[str, Tracks]:
        self.check_classes(detections)
        if enhance is None and self._batched and len({t.last_timestamp for t in self.trackers.values()}) == 1:
            return self._batched_step(detections, timestamp, ego_xy)
        out = {}
        for name, tracker in self.trackers.items():
            dets = detections.get(name)
            if dets is None:
                dets = ClassDetections.empty(self.dtype)
            out[name] = tracker.step(dets, timestamp, ego_xy, None if enhance is None else enhance.get(name))
        return out

    # --- the batched step ------------------------------------------------------------------------------
    # Between batched steps the POs of all classes stay stacked in one joint state (POs of a class in their
    # order, classes interleaved; `cls` names each PO's class), so the particles are copied once per step
    # (pruning and births), never split and re-stacked. A class tracker's `pos` is copied out of it only
    # when read (per-class stepping with hooks, tests); once any class holds its own state again, the next
    # batched step re-stacks them.

    def _joint_valid(self) -> bool:
        return getattr(self, "_joint", None) is not None and all(t._pos is None for t in self.trackers.values())

    def _joint_state(self):
        """(POs of all classes, class index of each PO [N])."""
        trackers = list(self.trackers.values())
        if self._joint_valid():
            return self._joint
        pos = [t.pos for t in trackers]
        fields = type(pos[0]).__dataclass_fields__
        stacked = type(pos[0])(*(torch.cat([getattr(p, f) for p in pos]) for f in fields))
        return stacked, torch.repeat_interleave(torch.arange(len(trackers)), torch.tensor([len(p) for p in pos]))

    def _set_joint(self, pos, cls: torch.Tensor) -> None:
        self._joint = (pos, cls)
        for k, tracker in enumerate(self.trackers.values()):
            tracker._pos, tracker._from_joint = None, (lambda k=k: self._class_pos(k))

    def _class_pos(self, k: int):
        pos, cls = self._joint
        return pos.select(cls == k)

    def _stacked_detections(self, detections: Mapping, ego_xy) -> tuple[ClassDetections, torch.Tensor]:
        """The detections of all classes inside their ROIs, stacked (classes in order), and their class [J]."""
        dets = []
        for name, tracker in self.trackers.items():
            d = detections.get(name)
            dets.append(ClassDetections.empty(self.dtype) if d is None else tracker._as_detections(d, False))
        meas = ClassDetections(*(torch.cat([getattr(d, f) for d in dets]) for f in ("z", "size", "height", "yaw", "score")))
        if not bool(torch.isfinite(meas.z).all()):
            bad = [name for name, d in zip(self.trackers, dets) if not bool(torch.isfinite(d.z).all())]
            raise ValueError(f"measurements of class(es) {bad} contain NaN or inf")
        zcls = torch.repeat_interleave(torch.arange(len(dets)), torch.tensor([len(d) for d in dets]))
        if ego_xy is not None and len(meas):
            inside = meas.roi_mask(ego_xy, self._table["roi"][zcls])
            if not bool(inside.all()):
                meas, zcls = meas.select(inside), zcls[inside]
        return meas, zcls

    def _batched_step(self, detections: Mapping[str, ClassDetections | torch.Tensor], timestamp: float,
                      ego_xy) -> dict[str, Tracks]:
        """`step` of all classes at once (see the class docstring); the same steps as `BpClassTracker.step`."""
        table, trackers = self._table, list(self.trackers.values())
        meas, zcls = self._stacked_detections(detections, ego_xy)
        dt = trackers[0].elapsed(timestamp)
        pos, cls = self._joint_state()
        if dt is not None and len(pos):
            self._batch_predict(pos, cls, dt)
            pos.existence = table["survival"][cls] * pos.existence
        for t in trackers:
            t.last_timestamp = float(timestamp)

        z = meas.z
        messages = self._batch_messages(pos, cls, z, zcls)
        xi = xi_from_log_evidence(z, table["xi_const"][zcls], table["xi_var"][zcls])
        if table["score_log_ratio"] is not None:
            messages.beta, xi = apply_score_likelihood(
                messages.beta, xi, batched_score_log_ratio(meas.score, zcls, table["score_log_ratio"]))
        p_legacy, p_new = association_marginals(messages.beta, xi, *self._association)
        self._batch_update(pos, messages, p_legacy, cls)
        update_attributes(pos, meas, p_legacy)

        keep = torch.nonzero(pos.existence.detach() >= table["prune"][cls]).squeeze(1)
        existence = p_new * (xi - 1.0) / xi
        born = torch.nonzero(existence.detach() >= table["prune"][zcls]).squeeze(1)
        if len(born):
            new = self._batch_new(meas.select(born), existence[born], zcls[born])
            new.ids = self._name_new_pos(zcls[born])
            pos, cls = pos.select_cat(keep, new), torch.cat([cls[keep], zcls[born]])
        elif len(keep) < len(pos):
            pos, cls = pos.select(keep), cls[keep]
        self._set_joint(pos, cls)
        return self._class_tracks(pos, cls)

    def _name_new_pos(self, born_cls: torch.Tensor) -> torch.Tensor:
        """Identities of POs born in this step (born_cls sorted by class): each class's next ones, in order."""
        counts = torch.bincount(born_cls, minlength=len(self.trackers))
        first = torch.cumsum(counts, 0) - counts
        next_ids = torch.tensor([t.next_id for t in self.trackers.values()])
        for tracker, count in zip(self.trackers.values(), counts.tolist()):
            tracker.next_id += count
        return next_ids[born_cls] + torch.arange(len(born_cls)) - first[born_cls]

    def _class_tracks(self, pos, cls: torch.Tensor) -> dict[str, Tracks]:
        """Tracks of every class from the joint state (each class's POs in their order)."""
        order = torch.argsort(cls, stable=True)
        counts = torch.bincount(cls, minlength=len(self.trackers)).tolist()
        declared = pos.existence.detach() > self._table["declare"][cls]
        columns = [torch.index_select(value, 0, order).split(counts) for value in (
            pos.ids, pos.estimate, pos.existence, declared, pos.size, pos.height, pos.yaw, pos.score, pos.misses)]
        return {name: Tracks(*(c[k] for c in columns)) for k, name in enumerate(self.trackers)}

    def _batch_pairs(self, predicted_mean: torch.Tensor, predicted_var: torch.Tensor, cls: torch.Tensor,
                     z: torch.Tensor, zcls: torch.Tensor) -> torch.Tensor:
        """The gated pairs [K, 2] (sorted by PO) of POs and measurements of the same class."""
        if not (len(cls) and len(z)):
            return torch.zeros(0, 2, dtype=torch.long)
        total_var = predicted_var + self._table["meas_var"][cls]
        inside = gate_distance2(predicted_mean, total_var, z) < self._table["gate2"][cls][:, None]
        return torch.nonzero(inside & (cls[:, None] == zcls[None, :]))

    # The particle belief representation of the batched step (GaussianMultiClassTracker overrides these).
    def _batch_predict(self, pos: PoSet, cls: torch.Tensor, dt: float) -> None:
        motion = next(iter(self.trackers.values())).motion
        pos.particles = motion.predict_particles(pos.particles, dt, self.generator,
                                                 noise_std=self._table["driving_std"][cls])

    def _batch_messages(self, pos: PoSet, cls: torch.Tensor, z: torch.Tensor, zcls: torch.Tensor) -> LegacyMessages:
        particles, table = pos.particles, self._table
        self._predicted_estimate = mmse(particles, self.dtype)
        mean, var = predicted_moments(particles, self.dtype, self._predicted_estimate)
        pair_index = self._batch_pairs(mean, var, cls, z, zcls)
        pi = pair_index[:, 0]
        rows = torch.unique_consecutive(pi)
        offset, term = pair_log_likelihood(centred_measurements(particles, mean, rows), mean, z, pair_index, None,
                                           rows, 1.0 / table["meas_std"][cls[rows]], table["log_normaliser"][cls[pi]])
        log_mean_l, shape = particle_pair_messages(offset, term, table["ratio_const"][cls[pi]])
        beta, share = beta_from_likelihoods(pos.existence, log_mean_l, pair_index, len(pos), len(z),
                                            table["detection"][cls])
        return LegacyMessages(beta=beta, pair_index=pair_index, shape=shape, missed_detection_share=share)

    def _batch_update(self, pos: PoSet, messages: LegacyMessages, p_legacy: torch.Tensor, cls: torch.Tensor) -> None:
        particle_update(pos, messages, p_legacy, self._predicted_estimate, self.generator,
                        self._table["rejuvenation_ess"][cls])

    def _batch_new(self, detections: ClassDetections, existence: torch.Tensor, zcls: torch.Tensor) -> PoSet:
        tracker = next(iter(self.trackers.values()))
        born = sample_gaussian_births(detections.z, self._table["birth_gain"][zcls], self._table["birth_var"][zcls],
                                      tracker.params.num_particles, self.generator, tracker.particle_dtype)
        return new_particle_pos(detections, existence, born, self.dtype)

    def run(self, frames: Iterable) -> Iterator[tuple[object, dict[str, Tracks]]]:
        """Stone Soup-style loop over `nebp_lightning.data.frames.Frame`s: `for frame, tracks in tracker.run(frames)`."""
        for frame in frames:
            yield frame, self.step(frame.detections, frame.timestamp, frame.ego_xy)
