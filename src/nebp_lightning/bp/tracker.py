"""The BP multiobject tracker (paper Sec. II and III-A; bp-mot.md, "One time step") as one batched program.

`bp_step` is the time step of the paper for the POs and measurements of any number of classes at once, one
function per step: `prediction`, legacy messages beta (the belief backend's `legacy_messages`), new-PO
messages xi (`new_po_messages`), the enhancement hook, data association (`association_marginals`), the
belief update (the backend's `update`), `new_po_existence`, `pruning`, birth (the backend's `birth`) and
identities; `declaration` marks the declared POs. Per-class parameters are rows of a `ClassTable`,
gathered per PO / measurement by class index; the gate never pairs different classes, so the one data
association runs on a block-diagonal beta (BP on disconnected factor graphs is BP on each).

`ClassTracker` tracks one class: that program with one class. `MultiClassTracker` runs every class as one
program, or (with enhancement hooks, NEBP+) each class's tracker on its own. A belief backend supplies the
representation: `ParticleBeliefs` here (the paper's), `bp.gaussian.GaussianBeliefs` in closed form.

The NEBP+ networks plug in between the messages and the data association: `step(..., enhance=fn)` calls
`fn(context) -> (beta, xi)` with a `StepContext`; gradients flow from the returned messages through every
data-association iteration into the updated existence probabilities. Resampling, pruning and declaration
are outside the gradient path.

Every tensor follows the device of the tracker (`.to(device)`; the detections are moved to it).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import torch

from nebp_lightning.bp.association import PairMatrix, association_marginals
from nebp_lightning.bp.memory import reuse_freed_memory
from nebp_lightning.bp.kalman import birth_gaussian, class_kalman_prediction
from nebp_lightning.bp.messages import LegacyMessages, gate, gated_messages, new_po_messages, predicted_moments
from nebp_lightning.bp.noise import FreshNormals, NormalPool
from nebp_lightning.bp.models import MotionModel, PositionVelocityMeasurement, make_motion_model
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.particles import (degenerate, gaussian_particles, mmse, moment_matched_redraw,
                                         posterior_weights, sample_birth_particles, systematic_resample)
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.data.frames import ClassDetections


@dataclass
class _PoFields:
    """What every PO set has besides its belief representation: existence [N] (may carry gradients),
    identities [N], the box stored at birth [N, 3] (box feature of the affinity network), the attributes of
    the detection that last updated the PO (size, height, yaw, score: what a submitted box shows), the
    estimate [N, d] of the last update (a PO's BEV patch is taken there, paper eq. (D1)) and misses [N], the
    number of consecutive steps since a detection last updated the PO (0 in a step that updates it; what
    the output policy decays a coasted PO's score by). Generic length / select / concatenate / move over all
    the tensor fields of a PO-set dataclass."""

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
    def empty_fields(state_dim: int, dtype: torch.dtype, device: torch.device | str) -> dict[str, torch.Tensor]:
        """These fields for zero POs."""
        z = lambda *s, dtype=dtype: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        return dict(existence=z(0), ids=z(0, dtype=torch.long), birth_box=z(0, 3), size=z(0, 3), height=z(0),
                    yaw=z(0), score=z(0), estimate=z(0, state_dim), misses=z(0, dtype=torch.long))

    @staticmethod
    def new_fields(detections: ClassDetections, existence: torch.Tensor, estimate: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
        """These fields for POs born at `detections` (identity -1 until named). The box fields are the
        detections' tensors, not copies (birth_box and size one tensor): no step writes a PO field in place."""
        num, device = len(detections), detections.z.device
        return dict(existence=existence, ids=torch.full((num,), -1, dtype=torch.long, device=device),
                    birth_box=detections.size, size=detections.size, height=detections.height,
                    yaw=detections.yaw, score=detections.score, estimate=estimate,
                    misses=torch.zeros(num, dtype=torch.long, device=device))

    def __len__(self) -> int:
        return int(self.existence.shape[0])

    def to(self, device: torch.device | str):
        """These POs on `device` (self when they are there already)."""
        if self.existence.device == torch.device(device):
            return self
        return type(self)(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))

    def select(self, index: torch.Tensor | slice, share: bool = False):
        """The POs picked by an index tensor, a boolean mask or a slice, every field copied (a slice: viewed;
        share: what a caller that discards self allows, see `PoSet.select`)."""
        if isinstance(index, slice):
            return type(self)(*(getattr(self, f)[index] for f in self.__dataclass_fields__))
        if index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        return type(self)(*(torch.index_select(getattr(self, f), 0, index) for f in self.__dataclass_fields__))

    @classmethod
    def cat(cls, parts: Sequence):
        return cls(*(torch.cat([getattr(p, f) for p in parts]) for f in parts[0].__dataclass_fields__))

    def select_cat(self, keep: torch.Tensor, new):
        """self.select(keep) followed by cat with new, copying every field once (particles are large); fields
        that are one tensor in both (the Gaussian backend's mean and estimate) stay one tensor."""
        out, done = [], {}
        for f in self.__dataclass_fields__:
            a, b = getattr(self, f), getattr(new, f)
            key = (id(a), id(b))
            if key in done:
                out.append(done[key])
                continue
            if a.numel() < 2**16 or a.requires_grad or b.requires_grad:  # small: fewer operations win
                value = torch.cat([torch.index_select(a, 0, keep), b])
            else:
                value = a.new_empty((len(keep) + b.shape[0], *a.shape[1:]))
                torch.index_select(a, 0, keep, out=value[: len(keep)])
                value[len(keep):] = b
            done[key] = value
            out.append(value)
        return type(self)(*out)


@dataclass
class PoSet(_PoFields):
    """The POs with particle beliefs; the other fields those of every PO set (`_PoFields`).

    A PO holds either particles or, while lazy (a new PO not yet gated, `ParticleBeliefs`), a Gaussian
    belief: mean [N, d] and covariance [N, d, d] (stale in the rows of particle POs). The particles live in
    a buffer particles [C, d, P] (component-major, equal weights): slot [N] names each PO's row (-1: lazy).
    The buffer has spare rows, so that POs get particles (`append_particles`) and are pruned (`select`)
    without copying everyone's: rows no slot names are free, and the rows in use are those below
    `rows_in_use()`. The estimate is the MMSE estimate: the particles' mean or the Gaussian's."""

    mean: torch.Tensor
    covariance: torch.Tensor
    slot: torch.Tensor
    particles: torch.Tensor

    PER_PO = ("existence", "ids", "birth_box", "size", "height", "yaw", "score", "estimate", "misses", "mean",
              "covariance", "slot")

    @property
    def lazy(self) -> torch.Tensor:
        """[N] bool: the POs without particles (Gaussian beliefs)."""
        return self.slot < 0

    def rows_in_use(self) -> int:
        """1 + the highest row of the buffer a PO holds (the rows a pass over every particle must cover)."""
        return int(self.slot.max()) + 1 if len(self.slot) else 0

    def particles_of(self, index: torch.Tensor) -> torch.Tensor:
        """The particles [n, d, P] of the POs `index` (an index tensor or a boolean mask), which must have them."""
        slot = self.slot[index]
        if bool((slot < 0).any()):
            raise ValueError("particles_of: lazy POs have no particles yet (ParticleBeliefs.materialise draws them)")
        return torch.index_select(self.particles, 0, slot)

    def append_particles(self, index: torch.Tensor, particles: torch.Tensor) -> None:
        """Give the lazy POs `index` these particles [n, d, P], in place: written into spare rows of the buffer,
        or (none left) the buffer's particles in use compacted into a new one of twice the size needed."""
        start = self.rows_in_use()
        if start + len(index) > len(self.particles):
            live = int((self.slot >= 0).sum())
            self._compact(2 * (live + len(index)))
            start = live
        self.particles[start:start + len(index)] = particles
        self.slot = self.slot.index_copy(0, index, torch.arange(start, start + len(index), device=index.device))

    def _compact(self, capacity: int) -> None:
        """The particles of the POs that have them copied to rows 0, 1, ... (in PO order) of a new buffer."""
        has = torch.nonzero(self.slot >= 0).squeeze(1)
        particles = self.particles.new_zeros((capacity, *self.particles.shape[1:]))
        torch.index_select(self.particles, 0, self.slot[has], out=particles[:len(has)])
        self.particles = particles
        self.slot = self.slot.index_copy(0, has, torch.arange(len(has), device=has.device))

    def select(self, index: torch.Tensor | slice, share: bool = False) -> "PoSet":
        """The POs picked by an index tensor, a boolean mask or a slice, with the particles of those that have
        them (copied; share: in the same buffer, unless most of its rows in use would be free: for a caller
        that discards self)."""
        if isinstance(index, slice):
            index = torch.arange(len(self), device=self.slot.device)[index]
        elif index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        out = PoSet(particles=self.particles, **{f: torch.index_select(getattr(self, f), 0, index)
                                                 for f in self.PER_PO})
        live = int((out.slot >= 0).sum())
        if not share:
            out._compact(live)
        elif 2 * live < out.rows_in_use():
            out._compact(2 * live)
        return out

    @classmethod
    def cat(cls, parts: Sequence["PoSet"]) -> "PoSet":
        """The POs of all parts in order, their particles copied into one buffer without spare rows."""
        parts = [p.select(slice(None)) for p in parts]  # compacted: rows 0.. in use
        offsets = [0]
        for p in parts[:-1]:
            offsets.append(offsets[-1] + len(p.particles))
        fields = {f: torch.cat([getattr(p, f) for p in parts]) for f in cls.PER_PO if f != "slot"}
        slot = torch.cat([torch.where(p.slot >= 0, p.slot + o, -1) for p, o in zip(parts, offsets)])
        return PoSet(slot=slot, particles=torch.cat([p.particles for p in parts]), **fields)

    def select_cat(self, keep: torch.Tensor, new: "PoSet") -> "PoSet":
        """self.select(keep) followed by cat with new (bp_step's pruning and birth: self and new are
        discarded, so the buffer is kept and only new particles are written)."""
        kept = self.select(keep, share=True)
        fields = {f: torch.cat([getattr(kept, f), getattr(new, f)]) for f in self.PER_PO if f != "slot"}
        out = PoSet(slot=torch.cat([kept.slot, torch.full_like(new.slot, -1)]), particles=kept.particles, **fields)
        has = torch.nonzero(new.slot >= 0).squeeze(1)
        if len(has):
            out.append_particles(len(kept) + has, torch.index_select(new.particles, 0, new.slot[has]))
        return out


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
class PairMessages:
    """What `StepContext.view` keeps of the messages: beta [I, J+1] (row-normalised) and the gated pairs
    pair_index [K, 2] (the belief update's own fields stay with the whole step)."""

    beta: torch.Tensor
    pair_index: torch.Tensor


@dataclass
class StepContext:
    """What an enhancement hook sees: the predicted legacy POs, the measurements inside the ROI, the BP
    messages beta (row-normalised, the paper's beta_hat) with their gated pairs, and xi."""

    legacy: _PoFields
    predicted_estimate: torch.Tensor
    detections: ClassDetections
    messages: LegacyMessages | PairMessages
    xi: torch.Tensor
    pair_mask: torch.Tensor

    def view(self, rows: torch.Tensor, cols: torch.Tensor) -> "StepContext":
        """The context of the POs `rows` and the measurements `cols` alone (index tensors, e.g. one class of a
        step of all classes); the pairs between them keep their messages."""
        device = self.xi.device
        po_map = torch.full((len(self.legacy),), -1, dtype=torch.long, device=device)
        po_map[rows] = torch.arange(len(rows), device=device)
        meas_map = torch.full((len(self.detections),), -1, dtype=torch.long, device=device)
        meas_map[cols] = torch.arange(len(cols), device=device)
        pairs = self.messages.pair_index
        i, j = po_map[pairs[:, 0]], meas_map[pairs[:, 1]]
        keep = torch.nonzero((i >= 0) & (j >= 0)).squeeze(1)
        beta = torch.index_select(self.messages.beta, 0, rows)
        messages = PairMessages(torch.index_select(beta, 1, torch.cat([cols.new_zeros(1), cols + 1])),
                                torch.stack([torch.index_select(i, 0, keep), torch.index_select(j, 0, keep)], dim=1))
        pair_mask = torch.index_select(torch.index_select(self.pair_mask, 0, rows), 1, cols)
        return StepContext(self.legacy.select(rows), torch.index_select(self.predicted_estimate, 0, rows),
                           self.detections.select(cols), messages, torch.index_select(self.xi, 0, cols), pair_mask)


Enhance = Callable[[StepContext], "tuple[torch.Tensor, torch.Tensor]"]
# The hook of all classes at once (`MultiClassTracker.step` with hooks that have `.joint`): the context of the
# stacked POs and measurements, the class row of each PO [N] and of each measurement [J], the rows' names.
JointEnhance = Callable[[StepContext, torch.Tensor, torch.Tensor, Sequence[str]], "tuple[torch.Tensor, torch.Tensor]"]


# --- the steps of the paper, each one function, for POs and measurements of any classes ----------------

def prediction(beliefs, pos, cls: torch.Tensor, dt: float, table: ClassTable) -> None:
    """Prediction (paper Sec. III-A, the message alpha): the beliefs through the motion model (the backend's
    `predict`) and the existence r_i <- p_s r_i, in place."""
    beliefs.predict(pos, cls, dt, table)
    pos.existence = torch.index_select(table.survival, 0, cls) * pos.existence


def inside_roi(meas: ClassDetections, zcls: torch.Tensor, ego_xy, table: ClassTable
               ) -> tuple[ClassDetections, torch.Tensor]:
    """The measurements inside their class's region of interest around ego_xy (all of them without ego_xy)."""
    if ego_xy is None or len(meas) == 0:
        return meas, zcls
    inside = meas.roi_mask(ego_xy, torch.index_select(table.roi, 0, zcls))
    return (meas, zcls) if bool(inside.all()) else (meas.select(inside), zcls[inside])


def hook_context(legacy, predicted_estimate: torch.Tensor, meas: ClassDetections, messages,
                 xi: torch.Tensor) -> StepContext | None:
    """What the enhancement hook sees in this step, the gated pairs as pair_mask [N, J]; None for a frame
    without measurements (the hook is not called)."""
    if not len(meas):
        return None
    if isinstance(messages.beta, PairMatrix):  # the networks read beta as a matrix
        messages.beta = messages.beta.dense()
    pair_mask = torch.zeros(len(legacy), len(meas), dtype=torch.bool, device=xi.device)
    if len(legacy):
        pair_mask[messages.pair_index[:, 0], messages.pair_index[:, 1]] = True
    return StepContext(legacy, predicted_estimate, meas, messages, xi, pair_mask)


def enhancement(enhance: Enhance, context: StepContext | None, messages, xi: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The NEBP+ hook (paper Sec. III-C): (beta, xi) enhanced by `enhance(context)`; without a context (no
    measurements) the messages as they are, and without legacy POs only the hook's xi is used."""
    if context is None:
        return messages.beta, xi
    beta_enh, xi_enh = enhance(context)
    return (messages.beta, xi_enh) if not len(context.legacy) else (beta_enh, xi_enh)


def update_attributes(legacy, detections: ClassDetections, p_legacy: torch.Tensor) -> None:
    """A PO whose most probable association is a measurement takes that detection's size, height, yaw, score
    and its misses restart at 0; every other PO counts one more miss."""
    if not len(legacy):
        return
    if not len(detections):
        legacy.misses = legacy.misses + 1
        return
    # the first maximum: 0 (not detected) wins ties
    best = p_legacy.argmax() if isinstance(p_legacy, PairMatrix) else p_legacy.detach().argmax(1)
    updated = best > 0
    legacy.misses = torch.where(updated, 0, legacy.misses + 1)
    if bool(updated.any()):
        best = (best - 1).clamp_min_(0)
        for name, mask in (("size", updated[:, None]), ("height", updated), ("yaw", updated), ("score", updated)):
            value = torch.index_select(getattr(detections, name), 0, best)
            setattr(legacy, name, torch.where(mask, value, getattr(legacy, name)))


def new_po_existence(p_new: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Existence of the new PO of each measurement (bp-mot.md step 5): r_j = p(b_j = 0) (xi_j - 1) / xi_j,
    i.e. C_j / (1 + C_j + sum_i mu_ij) with C_j = xi_j - 1 (eq. DA_xi)."""
    return p_new * (xi - 1.0) / xi


def pruning(existence: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """Indices of the POs kept: existence at least T_pru (one threshold per PO)."""
    return torch.nonzero(existence.detach() >= threshold).squeeze(1)


def declaration(existence: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """[N] bool: the POs declared, existence above T_dec (one threshold per PO)."""
    return existence.detach() > threshold


def new_identities(born_cls: torch.Tensor, trackers: Sequence) -> torch.Tensor:
    """Identities of the POs born in a step (born_cls sorted by class): each class's next ones, in order;
    advances every tracker's `next_id`."""
    ids = []
    for tracker, count in zip(trackers, torch.bincount(born_cls, minlength=len(trackers)).tolist()):
        ids.extend(range(tracker.next_id, tracker.next_id + count))
        tracker.next_id += count
    return torch.tensor(ids, dtype=torch.long, device=born_cls.device)


@dataclass
class PendingStep:
    """A time step up to the enhancement hook (`step_messages`): the predicted POs and their classes, the
    measurements and theirs, the messages beta and xi, and the context the hook will see."""

    pos: object
    cls: torch.Tensor
    meas: ClassDetections
    zcls: torch.Tensor
    messages: object
    predicted_estimate: torch.Tensor
    xi: torch.Tensor
    context: StepContext | None


def step_messages(beliefs, table: ClassTable, pos, cls: torch.Tensor, meas: ClassDetections, zcls: torch.Tensor,
                  dt: float | None, with_context: bool = True) -> PendingStep:
    """The first half of `bp_step`: prediction, the legacy messages beta and the new-PO messages xi (and the
    hook's context unless with_context is False: a step without enhancement needs none)."""
    if dt is not None and len(pos):
        prediction(beliefs, pos, cls, dt, table)
    messages, predicted_estimate = beliefs.legacy_messages(pos, cls, meas.z, zcls, table)
    xi = new_po_messages(meas.z, zcls, table)
    return PendingStep(pos, cls, meas, zcls, messages, predicted_estimate, xi,
                       hook_context(pos, predicted_estimate, meas, messages, xi) if with_context else None)


def step_update(beliefs, table: ClassTable, step: PendingStep, trackers: Sequence, enhance: Enhance | None = None):
    """The second half of `bp_step`: the enhancement hook, data association, belief update, pruning, birth."""
    pos, cls, meas, zcls, messages, xi = step.pos, step.cls, step.meas, step.zcls, step.messages, step.xi
    beta = messages.beta
    if enhance is not None:
        beta, xi = enhancement(enhance, step.context, messages, xi)
    p_legacy, p_new = association_marginals(beta, xi, table.num_iterations, table.tolerance)
    beliefs.update(pos, messages, p_legacy, cls, table, step.predicted_estimate)
    update_attributes(pos, meas, p_legacy)

    # New POs (one per measurement), pruned before their beliefs are drawn: a PO below T_pru never gets any.
    keep = pruning(pos.existence, torch.index_select(table.prune, 0, cls))
    existence = new_po_existence(p_new, xi)
    born = pruning(existence, torch.index_select(table.prune, 0, zcls))
    if len(born):
        born_cls = torch.index_select(zcls, 0, born)
        new = beliefs.birth(meas.select(born), torch.index_select(existence, 0, born), born_cls, table)
        new.ids = new_identities(born_cls, trackers)
        pos, cls = pos.select_cat(keep, new), torch.cat([torch.index_select(cls, 0, keep), born_cls])
    elif len(keep) < len(pos):
        pos, cls = pos.select(keep, share=True), torch.index_select(cls, 0, keep)
    return pos, cls, p_legacy


def bp_step(beliefs, table: ClassTable, pos, cls: torch.Tensor, meas: ClassDetections, zcls: torch.Tensor,
            dt: float | None, trackers: Sequence, enhance: Enhance | None = None):
    """One time step (paper Sec. III-A; bp-mot.md "One time step") of the POs `pos` of classes cls [N] with the
    measurements `meas` of classes zcls [J] (sorted by class), dt seconds after the last step (None: the
    first; or one per class row [C], `bp.scene_batch`). trackers: one per class (row of `table`), whose
    `next_id` names the new POs. Returns (the POs after the step, their classes, the association
    probabilities p_legacy [N, J+1], an `association.PairMatrix` for a large frame without hooks)."""
    pending = step_messages(beliefs, table, pos, cls, meas, zcls, dt, with_context=enhance is not None)
    return step_update(beliefs, table, pending, trackers, enhance)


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


def row_tracks(pos, cls: torch.Tensor, table: ClassTable) -> list[Tracks]:
    """The Tracks of every class row of `table` from POs of rows cls [N] (each row's POs in their order)."""
    order = torch.argsort(cls, stable=True)
    counts = torch.bincount(cls, minlength=len(table.survival)).tolist()
    declared = declaration(pos.existence, torch.index_select(table.declare, 0, cls))
    columns = [torch.index_select(value, 0, order).split(counts) for value in (
        pos.ids, pos.estimate, pos.existence, declared, pos.size, pos.height, pos.yaw, pos.score, pos.misses)]
    return [Tracks(*(c[k] for c in columns)) for k in range(len(counts))]


# --- the particle belief representation -----------------------------------------------------------------

class ParticleBeliefs:
    """Particle beliefs (the paper's implementation, Sec. IV-A): `num_particles` equally weighted particles
    per PO, stored in `particle_dtype` [N, d, P]; random numbers from `generator` (on the tracker's device),
    standard normals from a `bp.noise.NormalPool` of it (fresh draws with normal_pool=False). The steps of
    `bp_step` that depend on the representation: predict, legacy_messages, update, birth.

    Lazy births (lazy_births=True, `ClassParams.lazy_births`): a new PO keeps its Gaussian birth belief
    (`kalman.birth_gaussian`), predicted in closed form (`kalman.kalman_prediction`), until the frame it is
    first gated with a measurement; only then are its particles drawn (`materialise`), from that predicted
    Gaussian. The eager path's particles of such a PO are birth samples pushed through the linear-Gaussian
    motion model and never re-weighted (no gated pair, equal weights), i.e. i.i.d. samples of the same
    Gaussian: the lazy path is exact in distribution. Its estimate meanwhile is the Gaussian's mean (the
    expectation of the eager path's MMSE estimate), and the gate uses the Gaussian's exact moments."""

    def __init__(self, motion: MotionModel, num_particles: int, particle_dtype: torch.dtype,
                 generator: torch.Generator, normal_pool: bool = True, lazy_births: bool = True) -> None:
        reuse_freed_memory()  # see bp/memory.py: large per-frame tensors without page faults
        self.motion, self.num_particles, self.particle_dtype = motion, int(num_particles), particle_dtype
        self.normals = NormalPool(generator) if normal_pool else FreshNormals(generator)
        self.lazy_births = bool(lazy_births)

    @property
    def generator(self) -> torch.Generator:
        return self.normals.generator

    def reset(self) -> None:
        """Restart the pooled normals (the next draw redraws the pool from the generator)."""
        self.normals.reset()

    def empty(self, dtype: torch.dtype, device: torch.device) -> PoSet:
        d = self.motion.state_dim
        particles = torch.zeros(0, d, self.num_particles, dtype=self.particle_dtype, device=device)
        return PoSet(mean=torch.zeros(0, d, dtype=dtype, device=device),
                     covariance=torch.zeros(0, d, d, dtype=dtype, device=device),
                     slot=torch.zeros(0, dtype=torch.long, device=device), particles=particles,
                     **_PoFields.empty_fields(d, dtype, device))

    def to(self, device: torch.device) -> None:
        self.normals.to(generator_on(self.generator, device))

    def predict(self, pos: PoSet, cls: torch.Tensor, dt: float | torch.Tensor, table: ClassTable) -> None:
        """Every particle through the motion model with its class's driving noise, in place; the Gaussian of
        every lazy PO by the Kalman prediction with the same model. dt: a number, or one per class row [C]
        (`bp.scene_batch`)."""
        per_class = isinstance(dt, torch.Tensor)
        has = torch.nonzero(~pos.lazy).squeeze(1)
        if len(has):
            rows = pos.rows_in_use()  # free rows among them are predicted too (no gather)
            row_cls = torch.zeros(rows, dtype=torch.long, device=cls.device)
            row_cls[pos.slot[has]] = cls[has]
            self.motion.predict_particles(pos.particles[:rows], dt[row_cls] if per_class else dt, self.normals,
                                          noise_std=table.driving_std[row_cls])
        lazy = torch.nonzero(pos.lazy).squeeze(1)
        if len(lazy):
            mean, cov = class_kalman_prediction(pos.mean[lazy], pos.covariance[lazy], self.motion, dt, cls[lazy],
                                                table.driving_std)
            pos.mean, pos.covariance = pos.mean.index_copy(0, lazy, mean), pos.covariance.index_copy(0, lazy, cov)

    def materialise(self, pos: PoSet, index: torch.Tensor) -> None:
        """Particles for the lazy POs `index`, drawn from their Gaussian, in place (`PoSet.append_particles`)."""
        if not len(index):
            return
        mean, cov = pos.mean[index], pos.covariance[index]
        drawn, ok = gaussian_particles(mean, cov, self.num_particles, self.normals, self.particle_dtype)
        if not bool(ok.all()):  # numerically singular (extreme parameters): its marginal variances
            bad = torch.nonzero(~ok).squeeze(1)
            diagonal = torch.diag_embed(torch.diagonal(cov[bad], dim1=1, dim2=2))
            drawn[bad] = gaussian_particles(mean[bad], diagonal, self.num_particles, self.normals,
                                            self.particle_dtype)[0]
        pos.append_particles(index, drawn)

    def legacy_messages(self, pos: PoSet, cls: torch.Tensor, z: torch.Tensor, zcls: torch.Tensor,
                        table: ClassTable) -> tuple[LegacyMessages, torch.Tensor]:
        """(beta and the particle re-weighting of the gated pairs, the predicted MMSE estimate [N, d]).
        The gate of a particle PO uses its particles' moments, of a lazy PO its Gaussian's; the lazy POs
        with a gated pair are then materialised."""
        estimate, var = pos.mean.to(z.dtype), torch.diagonal(pos.covariance[:, :4, :4], dim1=1, dim2=2).to(z.dtype)
        has = torch.nonzero(~pos.lazy).squeeze(1)
        if len(has):
            rows, particles = pos.slot[has], pos.particles[:pos.rows_in_use()]
            row_estimate = mmse(particles, z.dtype)
            _, row_var = predicted_moments(particles, z.dtype, row_estimate)
            estimate, var = estimate.index_copy(0, has, row_estimate[rows]), var.index_copy(0, has, row_var[rows])
        pair_index = gate(estimate[:, :4], var, cls, z, zcls, table)
        gated = torch.unique_consecutive(pair_index[:, 0])
        self.materialise(pos, gated[pos.lazy[gated]])
        messages = gated_messages(pos.particles, estimate[:, :4], pos.existence, cls, z, pair_index, table, pos.slot)
        return messages, estimate

    def update(self, pos: PoSet, messages: LegacyMessages, p_legacy: torch.Tensor, cls: torch.Tensor,
               table: ClassTable, predicted_estimate: torch.Tensor) -> None:
        """Belief update of the legacy POs in place: existence and weights (`posterior_weights`), then new
        equally weighted particles: systematic resampling, or for a degenerate PO (effective sample size
        below rejuvenation_ess P) the redraw from its weighted moments (`moment_matched_redraw`, which
        replaces its resampling); MMSE estimates. The POs with gated pairs all have particles (see
        `legacy_messages`); a lazy PO keeps its predicted Gaussian."""
        existence, touched, weights = posterior_weights(messages.shape, messages.pair_index, p_legacy,
                                                        messages.missed_detection_share)
        pos.existence = existence
        # A PO without gated pairs keeps equal weights, and systematic resampling of equal weights is the
        # identity: only the POs with gated pairs get new particles (and new MMSE estimates).
        estimate = predicted_estimate
        if len(touched):
            estimate = estimate.clone()
            slot = pos.slot[touched]
            redraw = degenerate(weights, table.rejuvenation_ess[cls[touched]])
            if bool(redraw.any()):
                rows = torch.nonzero(redraw).squeeze(1)
                drawn, ok = moment_matched_redraw(torch.index_select(pos.particles, 0, slot[rows]),
                                                  weights[rows], self.normals)
                if not bool(ok.all()):  # a covariance that could not be factorised: that PO is resampled
                    rows, drawn = rows[ok], drawn[ok]
                    redraw[:] = False
                    redraw[rows] = True
                self._replace(pos, estimate, touched[rows], slot[rows], drawn)
            rows = torch.nonzero(~redraw).squeeze(1)
            if len(rows):
                before = torch.index_select(pos.particles, 0, slot[rows])
                self._replace(pos, estimate, touched[rows], slot[rows],
                              systematic_resample(before, weights[rows], self.generator))
        pos.estimate = estimate

    @staticmethod
    def _replace(pos: PoSet, estimate: torch.Tensor, index: torch.Tensor, slot: torch.Tensor,
                 particles: torch.Tensor) -> None:
        """The particles (rows `slot`) of the POs `index`, in place (a PO set's particles are its own tensor:
        `bp_step` shares them only between the PO sets before and after a step), and their MMSE estimates."""
        pos.particles.index_copy_(0, slot, particles)
        estimate[index] = mmse(particles, estimate.dtype)

    def birth(self, detections: ClassDetections, existence: torch.Tensor, zcls: torch.Tensor,
              table: ClassTable) -> PoSet:
        """New POs (identity -1 until named) with their birth belief (`birth_belief`): lazy (its Gaussian),
        or with particles drawn from it."""
        gain, var = table.birth_gain[zcls], table.birth_var[zcls]
        mean, cov = birth_gaussian(detections.z, gain, var)
        num, device = len(detections), detections.z.device
        if self.lazy_births:
            particles = torch.zeros(0, self.motion.state_dim, self.num_particles, dtype=self.particle_dtype,
                                    device=device)
            return PoSet(mean=mean, covariance=cov, slot=torch.full((num,), -1, dtype=torch.long, device=device),
                         particles=particles, **PoSet.new_fields(detections, existence, mean.clone()))
        particles = sample_birth_particles(detections.z, gain, var, self.num_particles, self.normals,
                                           self.particle_dtype)
        return PoSet(mean=mean, covariance=cov, slot=torch.arange(num, device=device), particles=particles,
                     **PoSet.new_fields(detections, existence, mmse(particles, detections.z.dtype)))


def generator_on(generator: torch.Generator, device: torch.device | str) -> torch.Generator:
    """`generator` itself on its device; on another one a new generator with its initial seed (a CUDA
    stream is not the CPU's anyway)."""
    device = torch.device(device)
    if generator.device.type == device.type:
        return generator
    return torch.Generator(device=device).manual_seed(generator.initial_seed())


# --- the trackers ----------------------------------------------------------------------------------------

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
