"""Temporal support of a detection (not in the paper): what the detection file said at this place in the frames
before.

For detection j of class c at frame k, the boxes of frames k-H..k-1 (after the input stage; H = SUPPORT_FRAMES)
are moved to frame k with their own velocity, x + dt v, dt their time before frame k. Against a set of such
boxes, the support of j is (d_j, s_j): d_j the distance from z_j to the nearest of them, capped at
SUPPORT_MAX_DISTANCE, and s_j that box's score (0 when none lies within the cap, at a scene's first frame, or
when the set is empty). `ClassDetections.support` [J, 4] holds it twice:
    columns 0, 1: against the boxes of class c (the temporal support; D_Far reads it with
                  model.networks.use_support);
    columns 2, 3: against the boxes of every other tracking class (the cross-class support; D_Far reads it
                  with model.networks.use_cross_support).
A false alarm of a detector is mostly new at every frame, an object's detection mostly continues one; BP sees
the same history only through the POs it has already formed. A detection that carries the wrong class (a car
reported as a truck in one frame) has no support of its class but the cross-class support of the object's
boxes of the right class, which an object entering the scene has not. Computed from the detection file alone,
the same way for training and evaluation.

H = 3 rather than 1 because an object is often missing from the frame before: on the embedded synth_test
after the input stage, 28 % of the true detections have no box of their object in frame k-1 (a miss, or a
score under the stage's threshold) and 12 % none in k-3..k-1 (mostly objects entering the scene), while the
false alarms away from any object with a box of their class within 2 m go from 9 % to 12 %.
"""

from __future__ import annotations

import dataclasses

import torch

from nebp_lightning.data.frames import ClassDetections, Frame

SUPPORT_MAX_DISTANCE = 10.0  # metres; further boxes give no support (and D_Far reads d_j / this)
SUPPORT_FRAMES = 3  # the frames before a detection that its support looks at


def nearest_support(z: torch.Tensor, boxes: tuple[torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
    """[J, 2] (d_j, s_j) of measurements z [J, >=2] against boxes (moved xy [P, 2], scores [P]) already moved
    to z's time (None or P = 0: no box)."""
    support = torch.zeros(len(z), 2, dtype=z.dtype, device=z.device)
    support[:, 0] = SUPPORT_MAX_DISTANCE
    if boxes is None or len(boxes[0]) == 0 or len(z) == 0:
        return support
    moved_xy, score = boxes
    distance, nearest = (z[:, None, :2] - moved_xy[None]).norm(dim=2).min(dim=1)
    support[:, 0] = distance.clamp(max=SUPPORT_MAX_DISTANCE)
    support[:, 1] = torch.where(distance <= SUPPORT_MAX_DISTANCE, torch.index_select(score, 0, nearest), support[:, 1])
    return support


def temporal_support(detections: ClassDetections, previous: ClassDetections | None, dt: float) -> torch.Tensor:
    """[J, 2] (d_j, s_j) of `detections` given the detections `previous` dt seconds earlier (None: no previous
    frame)."""
    boxes = None if previous is None else (previous.z[:, :2] + dt * previous.z[:, 2:4], previous.score)
    return nearest_support(detections.z, boxes)


def with_temporal_support(frames: list[Frame], history: int = None) -> list[Frame]:
    """The frames of one scene (in time order) with `ClassDetections.support` [J, 4] filled for every class
    against the boxes of the `history` frames before each (default SUPPORT_FRAMES; module docstring)."""
    history = SUPPORT_FRAMES if history is None else int(history)
    if history < 1:
        raise ValueError(f"the temporal support needs history >= 1 frame, got {history!r}")
    out = []
    for k, frame in enumerate(frames):
        boxes = _PreviousBoxes([(f, frame.timestamp - f.timestamp) for f in frames[max(0, k - history):k]])
        detections = {name: dataclasses.replace(dets, support=torch.cat(
                          [nearest_support(dets.z, boxes.of(name)), nearest_support(dets.z, boxes.other_than(name))], 1))
                      for name, dets in frame.detections.items()}
        out.append(dataclasses.replace(frame, detections=detections))
    return out


class _PreviousBoxes:
    """The boxes of earlier frames [(frame, seconds before now)], every class at once, each moved to now."""

    def __init__(self, earlier: list[tuple[Frame, float]]) -> None:
        moved, scores, owners = [], [], []
        self.names: list[str] = []
        for frame, dt in earlier:
            for name, d in frame.detections.items():
                if not len(d):
                    continue
                if name not in self.names:
                    self.names.append(name)
                moved.append(d.z[:, :2] + dt * d.z[:, 2:4])
                scores.append(d.score)
                owners.append(torch.full((len(d),), self.names.index(name), device=d.z.device))
        if self.names:
            self.xy, self.score, self.owner = torch.cat(moved), torch.cat(scores), torch.cat(owners)

    def _pick(self, name: str, same: bool) -> tuple[torch.Tensor, torch.Tensor] | None:
        if not self.names:
            return None
        if name not in self.names:
            return None if same else (self.xy, self.score)
        keep = (self.owner == self.names.index(name)) == same
        return self.xy[keep], self.score[keep]

    def of(self, name: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        return self._pick(name, True)

    def other_than(self, name: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        return self._pick(name, False)
