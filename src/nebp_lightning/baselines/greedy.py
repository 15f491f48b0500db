"""BASELINE, not the paper's method: a CenterPoint-style greedy nearest-neighbour tracker.

Yin, Zhou and Krähenbühl, "Center-based 3D object detection and tracking" (CVPR 2021), tracking step:
per class, move every track by its velocity (x += v dt), then take the detections from the highest score
down and give each the nearest still unmatched track within a class-dependent centre distance. Unmatched
detections start tracks; a track survives ``max_age`` frames without a detection. It is here as the
reference point that the BP tracker and NEBP+ must beat, and to exercise the evaluation end to end.

Output policy (nuscenes-format.md): a matched or new track is submitted at its detection with the
detection score; a coasting track (unmatched, still alive) is submitted at its predicted position with
score ``last detection score * coast_decay ** misses``, which gains AMOTA because the devkit scores a track
by the mean score of its boxes: a coasting box bridges a missed detection (fewer identity switches, higher
recall) and its decayed score keeps it at the low-recall end of the curve (``coast_decay=0``: matched boxes
only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nebp_lightning.data.frames import ClassDetections, Frame
from nebp_lightning.eval.submission import TrackBox, yaw_to_quaternion

# CenterPoint's nuScenes matching thresholds (metres between centres after prediction).
CENTERPOINT_DISTANCE: dict[str, float] = {
    "bicycle": 2.5,
    "bus": 5.5,
    "car": 4.0,
    "motorcycle": 4.0,
    "pedestrian": 1.0,
    "trailer": 3.0,
    "truck": 4.0,
}


@dataclass
class _Track:
    tracking_id: str
    xy: np.ndarray  # [2]
    velocity: np.ndarray  # [2]
    size: tuple[float, float, float]
    height: float
    yaw: float
    score: float  # of the last detection that updated the track
    misses: int = 0


class GreedyTracker:
    """BASELINE greedy nearest-neighbour tracker (CenterPoint style); see the module docstring.

    max_age: frames a track survives without a detection. coast_decay: score factor per missed frame of a
    coasting track's submitted box; 0 submits matched boxes only. distance: per-class matching threshold
    in metres (default ``CENTERPOINT_DISTANCE``). Track ids are "0", "1", ... in order of birth since the
    last ``reset()``; a frame of a new scene drops the tracks of the previous one (ids keep counting).
    """

    def __init__(self, max_age: int = 3, coast_decay: float = 0.5, distance: dict[str, float] | None = None):
        if max_age < 0:
            raise ValueError(f"GreedyTracker: max_age must be >= 0, got {max_age}")
        if not 0.0 <= coast_decay <= 1.0:
            raise ValueError(f"GreedyTracker: coast_decay must be in [0, 1], got {coast_decay}")
        self.max_age = max_age
        self.coast_decay = coast_decay
        self.distance = dict(CENTERPOINT_DISTANCE if distance is None else distance)
        self.reset()

    def reset(self) -> None:
        """Forget all tracks and restart the track ids at "0"."""
        self._tracks: dict[str, list[_Track]] = {}
        self._next_id = 0
        self._scene_token: str | None = None
        self._timestamp: float | None = None

    def step(self, frame: Frame) -> list[TrackBox]:
        """Track one frame; return the boxes to submit for its sample (matched, new and coasting tracks)."""
        if frame.scene_token != self._scene_token:
            self._tracks = {}
            self._scene_token = frame.scene_token
            self._timestamp = None
        dt = 0.0 if self._timestamp is None else frame.timestamp - self._timestamp
        if dt < 0:
            raise ValueError(f"GreedyTracker: sample {frame.sample_token!r}: timestamp goes back in time by {-dt} s")
        self._timestamp = frame.timestamp

        boxes: list[TrackBox] = []
        for name in sorted(set(self._tracks) | set(frame.detections)):
            if name not in self.distance:
                raise KeyError(f"GreedyTracker: sample {frame.sample_token!r}: no distance threshold for class {name!r}")
            detections = frame.detections.get(name, ClassDetections.empty())
            self._tracks[name] = self._step_class(name, self._tracks.get(name, []), detections, dt)
            boxes.extend(self._box(frame.sample_token, name, track) for track in self._tracks[name] if self._submitted(track))
        return boxes

    def _step_class(self, name: str, tracks: list[_Track], detections: ClassDetections, dt: float) -> list[_Track]:
        for track in tracks:
            track.xy = track.xy + track.velocity * dt
        z = detections.z.detach().cpu().numpy().astype(np.float64)
        predicted = np.array([track.xy for track in tracks]).reshape(-1, 2)
        distance = np.linalg.norm(z[:, None, :2] - predicted[None, :, :], axis=2)  # [J, I]
        matched_track = np.zeros(len(tracks), dtype=bool)
        kept: list[_Track] = []
        score = detections.score.detach().cpu().numpy()
        for j in np.argsort(-score, kind="stable"):
            # A matched track takes the detection's state and keeps its id; an unmatched detection starts one.
            track = _Track(
                tracking_id="",
                xy=z[j, :2].copy(),
                velocity=z[j, 2:].copy(),
                size=tuple(float(v) for v in detections.size[j]),
                height=float(detections.height[j]),
                yaw=float(detections.yaw[j]),
                score=float(score[j]),
            )
            candidates = np.where(~matched_track & (distance[j] < self.distance[name]))[0]
            if len(candidates) > 0:
                i = int(candidates[np.argmin(distance[j, candidates])])
                matched_track[i] = True
                track.tracking_id = tracks[i].tracking_id
            else:
                track.tracking_id = str(self._next_id)
                self._next_id += 1
            kept.append(track)
        for i, track in enumerate(tracks):
            if not matched_track[i]:
                track.misses += 1
                if track.misses <= self.max_age:
                    kept.append(track)
        return kept

    def _submitted(self, track: _Track) -> bool:
        return track.misses == 0 or self.coast_decay > 0.0

    def _box(self, sample_token: str, name: str, track: _Track) -> TrackBox:
        return TrackBox(
            sample_token=sample_token,
            translation=(float(track.xy[0]), float(track.xy[1]), track.height),
            size=track.size,
            rotation=yaw_to_quaternion(track.yaw),
            velocity=(float(track.velocity[0]), float(track.velocity[1])),
            tracking_id=track.tracking_id,
            tracking_name=name,
            tracking_score=track.score * self.coast_decay**track.misses,
        )
