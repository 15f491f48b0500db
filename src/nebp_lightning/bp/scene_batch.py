"""Several scenes tracked as one BP program (`eval.scene_batch`): more frames per second, the same tracks.

At a frame's sizes (a hundred POs, twenty measurements) a BP step is a few hundred small tensor operations,
and their per-operation overhead, not the arithmetic, is its cost (docs/benchmark.md). Scenes are
independent, so B scenes can step together: scene slot b and class k are row b * C + k of one `ClassTable`
(the classes' rows repeated B times). The gate never pairs different rows, so the one data association runs
on a block-diagonal beta (held as its pairs, `association.PairMatrix`, and gated over the same-row pairs
only: the cost stays linear in B): BP on disconnected factor graphs is BP on each, and every scene's tracks
are those of tracking it alone, up to rounding and the association's early stop, which is tested over the
whole batch (the same argument as the batched classes of `MultiClassTracker`). Each
scene keeps its own time steps (dt one per row when they differ), region of interest and identities.

Runs the program of a `MultiClassTracker` without enhancement hooks (BP; the networks' hooks see one scene at a time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from nebp_lightning.bp.po_set import Tracks
from nebp_lightning.bp.step import bp_step, inside_roi, row_tracks
from nebp_lightning.bp.tracker import MultiClassTracker, stack_detections
from nebp_lightning.data.frames import Frame


@dataclass
class _RowIds:
    """The identity counter of one (slot, class) row (what `bp.step.new_identities` advances)."""

    next_id: int = 0


class SceneBatchTracker:
    """Tracks up to `slots` scenes at once with the classes, parameters and belief backend of `tracker`.

    `start(slot)` begins a new scene in a slot (identities from 0), `step({slot: frame})` steps the slots
    given (each its scene's next frame) and returns {slot: {class: Tracks}}, as `MultiClassTracker.step` does
    for one scene; `release(slot)` drops a slot's POs when its scene ends. A started slot must get a frame in
    every step until it is released (its POs would otherwise miss a prediction). The particle backend draws
    from the tracker's batched random stream, so its Monte Carlo noise differs from tracking the scenes one
    by one.
    """

    def __init__(self, tracker: MultiClassTracker, slots: int) -> None:
        if not tracker._batched:
            raise ValueError("scene batching needs one belief layout for every class (see MultiClassTracker)")
        if int(slots) < 1:
            raise ValueError(f"slots must be at least 1, got {slots!r}")
        self.slots, self.classes = int(slots), list(tracker.trackers)
        self.dtype, self.device = tracker.dtype, tracker.device
        self.table = tracker.table.repeat(self.slots)
        self.beliefs = tracker._beliefs(list(tracker.trackers.values()) * self.slots, tracker.generator)
        self.reset()

    def reset(self) -> None:
        """Every slot empty."""
        self.pos = self.beliefs.empty(self.dtype, self.device)
        self.cls = torch.zeros(0, dtype=torch.long, device=self.device)
        self.rows = [_RowIds() for _ in range(len(self.table.survival))]
        self.last_timestamp: list[float | None] = [None] * self.slots
        self.started: set[int] = set()

    def start(self, slot: int) -> None:
        """A new scene in `slot` (released first if it holds one): identities from 0, no time step yet."""
        if not 0 <= slot < self.slots:
            raise ValueError(f"slot must be in [0, {self.slots}), got {slot!r}")
        self.release(slot)
        num_classes = len(self.classes)
        for row in self.rows[slot * num_classes:(slot + 1) * num_classes]:
            row.next_id = 0
        self.last_timestamp[slot] = None
        self.started.add(slot)

    def release(self, slot: int) -> None:
        """The scene in `slot` ended: its POs dropped."""
        self.started.discard(slot)
        if not self.started:  # as a new tracker's (the particle buffer too)
            self.pos, self.cls = self.beliefs.empty(self.dtype, self.device), self.cls[:0]
        elif len(self.pos):
            keep = torch.nonzero(torch.div(self.cls, len(self.classes), rounding_mode="floor") != slot).squeeze(1)
            self.pos, self.cls = self.pos.select(keep, share=True), torch.index_select(self.cls, 0, keep)

    def step(self, frames: Mapping[int, Frame]) -> dict[int, dict[str, Tracks]]:
        """One time step of every slot in `frames` (its scene's next frame): every started slot."""
        slots = sorted(frames)
        if not slots:
            return {}
        num_classes = len(self.classes)
        per_row: list = [None] * len(self.table.survival)
        for slot in slots:
            unknown = sorted(set(frames[slot].detections) - set(self.classes))
            if unknown:
                raise ValueError(f"detections of unknown class(es) {unknown}; tracked: {sorted(self.classes)}")
            for k, name in enumerate(self.classes):
                per_row[slot * num_classes + k] = frames[slot].detections.get(name)
        dt = self._elapsed(frames)

        def name_of(row: int) -> str:
            return f"{self.classes[row % num_classes]} (scene {frames[row // num_classes].scene_token})"

        meas, zcls = stack_detections(per_row, name_of, self.dtype, self.device)
        ego = torch.tensor([frames.get(slot, frames[slots[0]]).ego_xy for slot in range(self.slots)],
                           dtype=self.dtype, device=self.device)  # [B, 2]; a waiting slot has no measurements
        slot_of = torch.div(zcls, num_classes, rounding_mode="floor")
        meas, zcls = inside_roi(meas, zcls, torch.index_select(ego, 0, slot_of), self.table)
        pos, cls, _ = bp_step(self.beliefs, self.table, self.pos, self.cls, meas, zcls, dt, self.rows)
        self.pos, self.cls = pos, cls
        tracks = row_tracks(pos, cls, self.table)
        return {slot: {name: tracks[slot * num_classes + k] for k, name in enumerate(self.classes)} for slot in slots}

    def _elapsed(self, frames: Mapping[int, Frame]) -> float | torch.Tensor | None:
        """The time step of this step: None when every slot begins its scene, one number when the slots with
        POs share it, else one per class row (a slot that waits or begins has no POs to predict: 0)."""
        missing = self.started - set(frames)
        if missing:
            raise ValueError(f"slot(s) {sorted(missing)} hold a scene but have no frame in this step "
                             "(release() them when their scene ends)")
        unstarted = set(frames) - self.started
        if unstarted:
            raise ValueError(f"slot(s) {sorted(unstarted)} got a frame without start()")
        dts = {}
        for slot, frame in frames.items():
            last = self.last_timestamp[slot]
            if last is not None:
                dts[slot] = float(frame.timestamp) - last
                if dts[slot] <= 0.0:
                    raise ValueError(f"timestamps must increase: got {frame.timestamp} after {last} "
                                     f"(scene {frame.scene_token})")
        for slot, frame in frames.items():
            self.last_timestamp[slot] = float(frame.timestamp)
        if not dts:
            return None
        if len(set(dts.values())) == 1:
            return next(iter(dts.values()))
        per_slot = [dts.get(slot, 0.0) for slot in range(self.slots)]
        return torch.tensor(per_slot, dtype=self.dtype, device=self.device).repeat_interleave(len(self.classes))


def track_in_slots(scenes: Sequence, slots: int):
    """(scene index, frame index) schedule of `scenes` (lists of frames) over `slots` slots: yields, per
    batched step, {slot: (scene index, frame index)}, a slot taking the next scene when its scene ends."""
    queue = iter(range(len(scenes)))
    active: dict[int, list[int]] = {}
    for slot in range(slots):
        _fill(active, slot, queue, scenes)
    while active:
        yield {slot: (scene, index) for slot, (scene, index) in active.items()}
        for slot in list(active):
            active[slot][1] += 1
            if active[slot][1] >= len(scenes[active[slot][0]]):
                del active[slot]
                _fill(active, slot, queue, scenes)


def _fill(active: dict, slot: int, queue, scenes: Sequence) -> None:
    for scene in queue:
        if len(scenes[scene]):
            active[slot] = [scene, 0]
            return
