"""The BP time step (paper Sec. II and III-A; bp-mot.md, "One time step") as one batched program.

`bp_step` is the time step of the paper for the POs and measurements of any number of classes at once, one
function per step: `prediction`, legacy messages beta (the belief backend's `legacy_messages`), new-PO
messages xi (`new_po_messages`), the enhancement hook, data association (`association_marginals`), the
belief update (the backend's `update`), `new_po_existence`, `pruning`, birth (the backend's `birth`) and
identities; `declaration` marks the declared POs. Per-class parameters are rows of a `ClassTable`,
gathered per PO / measurement by class index; the gate never pairs different classes, so the one data
association runs on a block-diagonal beta (BP on disconnected factor graphs is BP on each). A belief
backend supplies the representation: `bp.particle_beliefs.ParticleBeliefs` (the paper's),
`bp.gaussian.GaussianBeliefs` in closed form.

The NEBP+ networks plug in between the messages and the data association: `bp_step(..., enhance=fn)` calls
`fn(context) -> (beta, xi)` with a `StepContext`; gradients flow from the returned messages through every
data-association iteration into the updated existence probabilities. Resampling, pruning and declaration
are outside the gradient path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch

from nebp_lightning.bp.association import PairMatrix, association_marginals
from nebp_lightning.bp.messages import LegacyMessages, new_po_messages
from nebp_lightning.bp.po_set import Tracks, _PoFields
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.data.frames import ClassDetections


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


def row_tracks(pos, cls: torch.Tensor, table: ClassTable) -> list[Tracks]:
    """The Tracks of every class row of `table` from POs of rows cls [N] (each row's POs in their order)."""
    order = torch.argsort(cls, stable=True)
    counts = torch.bincount(cls, minlength=len(table.survival)).tolist()
    declared = declaration(pos.existence, torch.index_select(table.declare, 0, cls))
    columns = [torch.index_select(value, 0, order).split(counts) for value in (
        pos.ids, pos.estimate, pos.existence, declared, pos.size, pos.height, pos.yaw, pos.score, pos.misses)]
    return [Tracks(*(c[k] for c in columns)) for k in range(len(counts))]
