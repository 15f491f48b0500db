"""Temporal support of a detection (not in the paper): what the detection file said at this place in the frames
before.

For detection j of class c at frame k, the boxes of frames k-H..k-1 (after the input stage; H = SUPPORT_FRAMES, 1
by default: the frame before) are moved to frame k with their own velocity, x + dt v, dt their time before frame
k. Against a set of such boxes, the support of j is (d_j, s_j): d_j the distance from z_j to the nearest of them,
capped at SUPPORT_MAX_DISTANCE, and s_j that box's score (0 when none lies within the cap, at a scene's first
frame, or when the set is empty). `ClassDetections.support` [J, 4] holds it twice:
    columns 0, 1: against the boxes of class c (the temporal support; D_Far reads it with
                  model.networks.use_support);
    columns 2, 3: against the boxes of every other tracking class (the cross-class support; D_Far reads it
                  with model.networks.use_cross_support).
A false alarm of a detector is mostly new at every frame, an object's detection mostly continues one; BP sees
the same history only through the POs it has already formed. A detection that carries the wrong class (a car
reported as a truck in one frame) has no support of its class but the cross-class support of the object's
boxes of the right class, which an object entering the scene has not. Computed from the detection file alone,
the same way for training and evaluation.

An object is often missing from the frame before: on the embedded synth_test after the input stage, 28 % of
the true detections have no box of their object in frame k-1 (a miss, or a score under the stage's threshold)
and 12 % none in k-3..k-1 (mostly objects entering the scene), while the false alarms away from any object
with a box of their class within 2 m go from 9 % to 12 %. Yet H = 3 tracked no better than H = 1 without BEV
maps (README, "Results on the embedded data", session 13), so H = 1 stays the default.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from nebp_lightning.data.frames import Frame

SUPPORT_MAX_DISTANCE = 10.0  # metres; further boxes give no support (and D_Far reads d_j / this)
SUPPORT_FRAMES = 1  # the frames before a detection that its support looks at (README: 3 did not track better)


def with_temporal_support(frames: list[Frame], history: int | None = None) -> list[Frame]:
    """The frames of one scene (in time order) with `ClassDetections.support` [J, 4] filled for every class
    against the boxes of the `history` frames before each (default SUPPORT_FRAMES; module docstring)."""
    history = SUPPORT_FRAMES if history is None else int(history)
    if history < 1:
        raise ValueError(f"the temporal support needs history >= 1 frame, got {history!r}")
    return [_with_support(frame, frames[max(0, k - history):k]) for k, frame in enumerate(frames)]


def _with_support(frame: Frame, earlier: list[Frame]) -> Frame:
    """The frame with the support of all its classes' detections against the frames `earlier`, computed for
    every class at once (one distance matrix: a frame's ~7 classes cost one set of tensor calls, not seven)."""
    names = [name for name, d in frame.detections.items() if len(d)]
    moved = [(d.z[:, :2] + (frame.timestamp - f.timestamp) * d.z[:, 2:4], d.score, name)
             for f in earlier for name, d in f.detections.items() if len(d)]
    detections = dict(frame.detections)
    for name, dets in frame.detections.items():
        if not len(dets) or not moved:
            detections[name] = dataclasses.replace(dets, support=_no_support(dets.z))
    if names and moved:
        z = torch.cat([frame.detections[n].z[:, :2] for n in names])
        device, index = z.device, {n: i for i, n in enumerate(names)}
        owner = torch.repeat_interleave(torch.arange(len(names), device=device),
                                        torch.tensor([len(frame.detections[n]) for n in names], device=device))
        xy, score = torch.cat([m[0] for m in moved]), torch.cat([m[1] for m in moved])
        prev_owner = torch.repeat_interleave(torch.tensor([index.get(m[2], -1) for m in moved], device=device),
                                             torch.tensor([len(m[1]) for m in moved], device=device))
        same = owner[:, None] == prev_owner[None, :]
        distance = (z[:, None] - xy[None]).norm(dim=2)
        support = torch.cat([nearest_within(distance, same, score), nearest_within(distance, ~same, score)], dim=1)
        for name, part in zip(names, support.split([len(frame.detections[n]) for n in names])):
            detections[name] = dataclasses.replace(frame.detections[name], support=part)
    return dataclasses.replace(frame, detections=detections)


def nearest_within(distance: torch.Tensor, allowed: torch.Tensor, value: torch.Tensor,
                   cap: float = SUPPORT_MAX_DISTANCE) -> torch.Tensor:
    """[J, 2] (d_j, v_j) from distances [J, P] to the items `allowed` [J, P] (bool) with values [P]: the distance
    to the nearest allowed item, capped at `cap`, and its value (0 when none lies within the cap)."""
    distance = torch.where(allowed, distance, torch.full_like(distance, math.inf))
    nearest_distance, nearest = distance.min(dim=1)
    within = nearest_distance <= cap
    nearest_value = torch.where(within, torch.index_select(value, 0, nearest), torch.zeros_like(nearest_distance))
    return torch.stack([nearest_distance.clamp(max=cap), nearest_value], 1)


def _no_support(z: torch.Tensor) -> torch.Tensor:
    """[J, 4]: no box within SUPPORT_MAX_DISTANCE of either kind."""
    return z.new_tensor([SUPPORT_MAX_DISTANCE, 0.0] * 2).expand(len(z), 4).clone()
