"""Temporal support of a detection (not in the paper): what the detection file said at this place one frame
earlier.

For detection j of class c at frame k, the boxes of class c at frame k-1 (after the input stage) are moved to
frame k with their own velocity, x + dt v; the support of j is (d_j, s_j), d_j the distance from z_j to the
nearest of them, capped at SUPPORT_MAX_DISTANCE, and s_j that box's score (0 when none lies within the cap,
at a scene's first frame, or when frame k-1 has no box of the class). A false alarm of a detector is mostly
new at every frame, an object's detection mostly continues one; BP sees the same history only through the
POs it has already formed. Computed from the detection file alone, the same way for training and
evaluation, and read by D_Far with model.networks.use_support.
"""

from __future__ import annotations

import dataclasses

import torch

from nebp_lightning.data.frames import ClassDetections, Frame

SUPPORT_MAX_DISTANCE = 10.0  # metres; further boxes give no support (and D_Far reads d_j / this)


def temporal_support(detections: ClassDetections, previous: ClassDetections | None, dt: float) -> torch.Tensor:
    """[J, 2] (d_j, s_j) of `detections` given the same class's detections `previous` dt seconds earlier
    (None: no previous frame)."""
    z = detections.z
    support = torch.zeros(len(z), 2, dtype=z.dtype, device=z.device)
    support[:, 0] = SUPPORT_MAX_DISTANCE
    if previous is None or len(previous) == 0 or len(z) == 0:
        return support
    moved = previous.z[:, :2] + dt * previous.z[:, 2:4]
    distance, nearest = (z[:, None, :2] - moved[None]).norm(dim=2).min(dim=1)
    within = distance <= SUPPORT_MAX_DISTANCE
    support[:, 0] = distance.clamp(max=SUPPORT_MAX_DISTANCE)
    support[:, 1] = torch.where(within, torch.index_select(previous.score, 0, nearest), support[:, 1])
    return support


def with_temporal_support(frames: list[Frame]) -> list[Frame]:
    """The frames of one scene (in time order) with `ClassDetections.support` filled for every class."""
    out, previous = [], None
    for frame in frames:
        detections = {}
        for name, dets in frame.detections.items():
            before = None if previous is None else previous.detections.get(name)
            dt = 0.0 if previous is None else frame.timestamp - previous.timestamp
            detections[name] = dataclasses.replace(dets, support=temporal_support(dets, before, dt))
        out.append(dataclasses.replace(frame, detections=detections))
        previous = frame
    return out
