"""The BP trackers: `bp.step.bp_step` over frames, for one class or for all of them.

`ClassTracker` tracks one class: that program with one class. `MultiClassTracker` runs every class as one
program, or (with enhancement hooks, NEBP+) each class's tracker on its own. A belief backend supplies the
representation: `bp.particle_beliefs.ParticleBeliefs` here (the paper's), `bp.gaussian.GaussianBeliefs` in
closed form (`bp.gaussian.GaussianClassTracker`, `GaussianMultiClassTracker`). The NEBP+ networks plug in as
`step(..., enhance=fn)`, `fn(context) -> (beta, xi)` with a `StepContext` (`bp.step`).

Every tensor follows the device of the tracker (`.to(device)`; the detections are moved to it).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import torch

from nebp_lightning.bp.association import PairMatrix
from nebp_lightning.bp.models import MotionModel, PositionVelocityMeasurement, make_motion_model
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.particle_beliefs import ParticleBeliefs
from nebp_lightning.bp.po_set import Tracks
from nebp_lightning.bp.step import (Enhance, JointEnhance, PendingStep, bp_step, declaration, inside_roi, row_tracks,
                                    step_messages, step_update)
from nebp_lightning.bp.step import StepContext  # noqa: F401  (re-exported: enhancement hooks import it from here)
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.data.frames import ClassDetections


def as_detections(detections: ClassDetections | torch.Tensor, dtype: torch.dtype, device: torch.device,
                  check_finite: bool = True) -> ClassDetections:
    """Detections (or bare measurements [J, 4]) in the tracker's dtype and on its device, checked."""
    if isinstance(detections, torch.Tensor):
        detections = ClassDetections.from_z(detections)
    z = detections.z
    if z.dim() != 2 or z.shape[1] != 4:
        raise ValueError(f"measurements must be [J, 4] (x, y, vx, vy), got shape {tuple(z.shape)}")
    detections = detections.to(device, dtype)
    if check_finite and not torch.isfinite(detections.z).all():
        raise ValueError("measurements contain NaN or inf")
    return detections


def stack_detections(per_row: Sequence[ClassDetections | torch.Tensor | None], name_of: Callable[[int], str],
                     dtype: torch.dtype, device: torch.device) -> tuple[ClassDetections, torch.Tensor]:
    """The detections of every class row (None: none) stacked in row order, in dtype on device, and their
    row [J]; name_of(k) names row k in the error on NaN or inf."""
    empty = ClassDetections.empty(dtype, device)
    dets = [empty if d is None else as_detections(d, dtype, device, False) for d in per_row]
    meas = ClassDetections(*(torch.cat([getattr(d, f) for d in dets]) for f in ("z", "size", "height", "yaw", "score")))
    present = [d for d in dets if len(d)]
    if present and all(d.gt_instance is not None for d in present):  # the labels (training) travel along
        meas.gt_instance = torch.cat([d.gt_instance for d in present])
    if not bool(torch.isfinite(meas.z).all()):
        bad = [name_of(k) for k, d in enumerate(dets) if not bool(torch.isfinite(d.z).all())]
        raise ValueError(f"measurements of class(es) {bad} contain NaN or inf")
    counts = torch.tensor([len(d) for d in dets], dtype=torch.long, device=device)
    return meas, torch.repeat_interleave(torch.arange(len(dets), device=device), counts)


class BpClassTracker:
    """A tracker of one class: `bp_step` with a one-row `ClassTable`, the POs in `pos`, a belief backend
    (`beliefs`: `ParticleBeliefs` or `bp.gaussian.GaussianBeliefs`). Construct, feed frames with `step`,
    read `tracks()`; `.to(device)` moves it (state, parameters, random stream)."""

    def __init__(self, params: ClassParams, motion: MotionModel, beliefs, dtype: torch.dtype) -> None:
        self.params, self.motion, self.beliefs, self.dtype = params, motion, beliefs, dtype
        self.measurement = PositionVelocityMeasurement(params.meas_std_pos, params.meas_std_vel, params.outlier_prob,
                                                       params.outlier_scale)
        self.table = ClassTable.build([params], [motion], [self.measurement], dtype, "cpu")
        self.reset()

    @property
    def device(self) -> torch.device:
        return self.table.device

    @property
    def generator(self) -> torch.Generator | None:
        return self.beliefs.generator

    def to(self, device: torch.device | str):
        """This tracker on `device` (its POs, parameters and random stream); returns self."""
        device = torch.device(device)
        self.table = self.table.to(device)
        self.beliefs.to(device)
        if self._pos is not None:
            self._pos = self._pos.to(device)
        return self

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
        """Forget every PO (a new scene); the random stream and its pooled normals go on."""
        self.pos = self.beliefs.empty(self.dtype, self.device)
        self.last_timestamp: float | None = None
        self.next_id = 0

    def detach(self) -> None:
        """Cut the gradient history of the beliefs (truncated backpropagation between windows)."""
        self.pos.existence = self.pos.existence.detach()

    def elapsed(self, timestamp: float) -> float | None:
        """Seconds since the last step (None for the first); timestamps must increase."""
        if self.last_timestamp is None:
            return None
        dt = float(timestamp) - self.last_timestamp
        if dt <= 0.0:
            raise ValueError(f"timestamps must increase: got {timestamp} after {self.last_timestamp}")
        return dt

    def step(self, detections: ClassDetections | torch.Tensor, timestamp: float,
             ego_xy: tuple[float, float] | torch.Tensor | None = None, enhance: Enhance | None = None) -> Tracks:
        """One time step with the detections of this class (inside the ROI around ego_xy, when given)."""
        return self.finish_step(self.begin_step(detections, timestamp, ego_xy), enhance)

    def begin_step(self, detections: ClassDetections | torch.Tensor, timestamp: float,
                   ego_xy: tuple[float, float] | torch.Tensor | None = None) -> PendingStep:
        """`step` up to the enhancement hook (`step_messages`); `finish_step` completes it."""
        meas = as_detections(detections, self.dtype, self.device)
        zcls = torch.zeros(len(meas), dtype=torch.long, device=self.device)
        meas, zcls = inside_roi(meas, zcls, ego_xy, self.table)
        dt = self.elapsed(timestamp)
        self.last_timestamp = float(timestamp)
        pos = self.pos
        cls = torch.zeros(len(pos), dtype=torch.long, device=self.device)
        return step_messages(self.beliefs, self.table, pos, cls, meas, zcls, dt)

    def finish_step(self, step: PendingStep, enhance: Enhance | None = None) -> Tracks:
        self.pos, _, association = step_update(self.beliefs, self.table, step, [self], enhance)
        self.last_association = association.dense() if isinstance(association, PairMatrix) else association
        return self.tracks()

    def tracks(self) -> Tracks:
        pos = self.pos
        return Tracks(ids=pos.ids, state=pos.estimate, existence=pos.existence,
                      declared=declaration(pos.existence, self.table.declare[0]), size=pos.size,
                      height=pos.height, yaw=pos.yaw, score=pos.score, misses=pos.misses)


class ClassTracker(BpClassTracker):
    """Particle-based BP tracker for one class (`ParticleBeliefs`).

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
        motion = as_motion_model(motion_model, params)
        beliefs = ParticleBeliefs(motion, params.num_particles, particle_dtype, torch.Generator().manual_seed(seed),
                                  lazy_births=params.lazy_births)
        super().__init__(params, motion, beliefs, dtype)

    @property
    def particle_dtype(self) -> torch.dtype:
        return self.beliefs.particle_dtype


def as_motion_model(motion_model: str | MotionModel, params: ClassParams) -> MotionModel:
    return motion_model if isinstance(motion_model, MotionModel) else \
        make_motion_model(motion_model, params.driving_noise_std)


@dataclass
class MultiClassTracker:
    """One `ClassTracker` per class. `step` takes {class: detections} of one frame.

    Without enhancement hooks, `step` runs all classes as one `bp_step` (a `ClassTable` of all classes, one
    data association on the block-diagonal beta). Between batched steps the stacked state is kept (see "the
    batched step" below); a class tracker's `pos` is copied out of it when read, so both paths can be mixed.
    Hooks whose mapping has a `joint` hook (`JointEnhance`, NEBP+: `lit.enhancer.FrameHooks`) and cover every
    class keep the batched step: one hook call on the stacked classes. With other hooks (NEBP's GNN, the
    oracle) every class's tracker steps on its own (the same program with one class): every class
    up to its hook first (`begin_step`), then, when the hooks' mapping has a `prepare` method, one call
    `prepare({class: StepContext})` with the contexts of the classes whose hook will be called (e.g. to
    encode what all of them need in one batch), then each class's hook and the rest of its step (each class
    has its own random stream, so this order draws the same numbers as class after class). The batched
    particle path draws from one random stream (seeded with `seed`), so its Monte Carlo noise differs from
    the per-class one. `.to(device)` moves the whole tracker.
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
        self._batched = bool(trackers) and self._batchable(trackers)
        self.table = ClassTable.build([t.params for t in trackers], [t.motion for t in trackers],
                                      [t.measurement for t in trackers], self.dtype, "cpu") if self._batched else None
        self.beliefs = self._beliefs(trackers, torch.Generator().manual_seed(self.seed))

    def _batchable(self, trackers: list) -> bool:
        """One batched program needs one belief layout: same motion model, particles and births for every
        class."""
        return (len({(type(t.motion), t.motion.state_dim) for t in trackers}) == 1
                and len({t.params.num_particles for t in trackers}) == 1
                and len({t.params.lazy_births for t in trackers}) == 1
                and len({t.particle_dtype for t in trackers}) == 1)

    def _make(self, params: ClassParams, index: int) -> BpClassTracker:
        return ClassTracker(params, self.motion_model, seed=self.seed + index, dtype=self.dtype)

    def _beliefs(self, trackers: list, generator: torch.Generator):
        """The belief backend of the batched program (the classes' layout, this tracker's random stream)."""
        first = trackers[0] if trackers else ClassTracker(ClassParams(), self.motion_model)
        return ParticleBeliefs(first.motion, first.params.num_particles, first.particle_dtype, generator,
                               lazy_births=first.params.lazy_births)

    @property
    def generator(self) -> torch.Generator:
        return self.beliefs.generator

    @property
    def device(self) -> torch.device:
        return next(iter(self.trackers.values())).device if self.trackers else torch.device("cpu")

    def to(self, device: torch.device | str) -> "MultiClassTracker":
        """This tracker on `device`: every class's POs, parameters and random streams, and the joint state."""
        device = torch.device(device)
        for tracker in self.trackers.values():
            tracker.to(device)
        if self.table is not None:
            self.table = self.table.to(device)
        self.beliefs.to(device)
        if self._joint is not None:
            pos, cls = self._joint
            self._joint = (pos.to(device), cls.to(device))
        return self

    def reset(self) -> None:
        self._joint = None
        for tracker in self.trackers.values():
            tracker.reset()

    def _generators(self) -> list[torch.Generator]:
        return [self.generator] + [t.generator for t in self.trackers.values() if t.generator is not None]

    def rng_state(self) -> list[torch.Tensor]:
        """The states of every random stream (the batched one, then each class's), e.g. for a checkpoint:
        `reset()` keeps the streams going, so a resumed training run restores them with `set_rng_state`.
        Taking them restarts the pooled normals (`bp.noise.NormalPool`, redrawn from the streams on the next
        draw), so that what follows is a function of the returned states alone, as after `set_rng_state`."""
        self._restart_pools()
        return [g.get_state() for g in self._generators()]

    def _restart_pools(self) -> None:
        for beliefs in [self.beliefs] + [t.beliefs for t in self.trackers.values()]:
            beliefs.reset()

    def set_rng_state(self, states: list[torch.Tensor]) -> None:
        generators = self._generators()
        if len(states) != len(generators):
            raise ValueError(f"set_rng_state: {len(states)} states for {len(generators)} random streams")
        for generator, state in zip(generators, states):
            generator.set_state(state)
        self._restart_pools()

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
        joint = None if enhance is None or not set(self.trackers) <= set(enhance) else getattr(enhance, "joint", None)
        if ((enhance is None or joint is not None) and self._batched
                and len({t.last_timestamp for t in self.trackers.values()}) == 1):
            return self._batched_step(detections, timestamp, ego_xy, joint)
        steps = {}
        for name, tracker in self.trackers.items():
            dets = detections.get(name)
            if dets is None:
                dets = ClassDetections.empty(self.dtype, tracker.device)
            steps[name] = tracker.begin_step(dets, timestamp, ego_xy)
        prepare = getattr(enhance, "prepare", None)
        if prepare is not None:
            prepare({name: s.context for name, s in steps.items() if s.context is not None})
        return {name: tracker.finish_step(steps[name], None if enhance is None else enhance.get(name))
                for name, tracker in self.trackers.items()}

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
        if self._joint_valid():
            return self._joint
        pos = [t.pos for t in self.trackers.values()]
        counts = torch.tensor([len(p) for p in pos], dtype=torch.long, device=self.device)
        return type(pos[0]).cat(pos), torch.repeat_interleave(torch.arange(len(pos), device=self.device), counts)

    def _set_joint(self, pos, cls: torch.Tensor) -> None:
        self._joint = (pos, cls)
        for k, tracker in enumerate(self.trackers.values()):
            # a bound method, not a lambda: copy.deepcopy of the tracker then reads the copy's joint state
            tracker._pos, tracker._from_joint = None, functools.partial(self._class_pos, k)

    def _class_pos(self, k: int):
        pos, cls = self._joint
        return pos.select(cls == k)

    def _stacked_detections(self, detections: Mapping, ego_xy) -> tuple[ClassDetections, torch.Tensor]:
        """The detections of all classes inside their ROIs, stacked (classes in order), and their class [J]."""
        meas, zcls = stack_detections([detections.get(name) for name in self.trackers], list(self.trackers).__getitem__,
                                      self.dtype, self.device)
        return inside_roi(meas, zcls, ego_xy, self.table)

    def _batched_step(self, detections: Mapping[str, ClassDetections | torch.Tensor], timestamp: float,
                      ego_xy, joint: JointEnhance | None = None) -> dict[str, Tracks]:
        """`step` of all classes at once: `bp_step` with the table of all classes (and the hook of all
        classes, `joint`, when given)."""
        trackers = list(self.trackers.values())
        meas, zcls = self._stacked_detections(detections, ego_xy)
        dt = trackers[0].elapsed(timestamp)
        pos, cls = self._joint_state()
        for t in trackers:
            t.last_timestamp = float(timestamp)
        names = list(self.trackers)
        enhance = None if joint is None else (lambda ctx, cls=cls: joint(ctx, cls, zcls, names))
        pos, cls, _ = bp_step(self.beliefs, self.table, pos, cls, meas, zcls, dt, trackers, enhance)
        self._set_joint(pos, cls)
        return self._class_tracks(pos, cls)

    def _class_tracks(self, pos, cls: torch.Tensor) -> dict[str, Tracks]:
        """Tracks of every class from the joint state (each class's POs in their order)."""
        return dict(zip(self.trackers, row_tracks(pos, cls, self.table)))

    def run(self, frames: Iterable) -> Iterator[tuple[object, dict[str, Tracks]]]:
        """Stone Soup-style loop over `nebp_lightning.data.frames.Frame`s: `for frame, tracks in tracker.run(frames)`."""
        for frame in frames:
            yield frame, self.step(frame.detections, frame.timestamp, frame.ego_xy)
