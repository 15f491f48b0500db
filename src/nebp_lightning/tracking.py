"""Running a tracker over the scenes of a split: Tracks -> submission boxes, stats of the tracking loop.

Shared by `eval.py`, validation during training and the benchmarks. The output policy follows
nuscenes-format.md: every kept PO with existence at least `submit_threshold` is submitted (not only the
declared ones), scored by `tracking_score(existence, detection score)`, so that the devkit's threshold sweep
sees the whole recall range.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import torch
from tqdm.auto import tqdm

from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.tracker import MultiClassTracker, Tracks
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import Frame
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.submission import TrackBox, TrackingSubmission, tracking_score, yaw_to_quaternion


def build_class_params(defaults: Mapping, per_class: Mapping | None = None,
                       estimated: Mapping[str, Mapping] | None = None,
                       classes: Iterable[str] = TRACKING_CLASSES, score_likelihood: bool = False
                       ) -> dict[str, ClassParams]:
    """Per-class parameters: config defaults, overridden by estimated values, overridden by explicit per-class
    config entries (what a user writes on the command line wins). The estimated score densities
    (`score_log_ratio`) enter only with score_likelihood (tracker.score_likelihood); without it BP uses the
    paper's measurement model."""
    per_class = per_class or {}
    estimated = {name: {k: v for k, v in dict(values).items() if score_likelihood or k != "score_log_ratio"}
                 for name, values in dict(estimated or {}).items() if isinstance(values, Mapping)}
    unknown = sorted(set(per_class) - set(classes))
    if unknown:
        raise ConfigError(f"tracker.classes: unknown class(es) {unknown}; tracking classes: {list(classes)}")
    out = {}
    for name in classes:
        values = {**dict(defaults), **dict(estimated.get(name, {})), **dict(per_class.get(name) or {})}
        out[name] = ClassParams.from_mapping(values, where=f"tracker parameters of class {name!r}")
    return out


def make_tracker(tracker_cfg: Mapping, params: Mapping[str, ClassParams], seed: int = 0) -> MultiClassTracker:
    """The multi-class tracker of a tracker config: `backend` particle (the paper's) or gaussian."""
    backend = tracker_cfg.get("backend", "particle")
    motion_model = tracker_cfg.get("motion_model", "constant_acceleration")
    if backend == "particle":
        return MultiClassTracker(params, motion_model=motion_model, seed=int(seed))
    if backend == "gaussian":
        from nebp_lightning.bp.gaussian import GaussianMultiClassTracker

        return GaussianMultiClassTracker(params, motion_model=motion_model, seed=int(seed))
    raise ConfigError(f"tracker.backend must be 'particle' or 'gaussian', got {backend!r}")


def reset_peak_rss() -> bool:
    """Start a new peak-memory window: Linux (>= 4.0) resets the process's resident high-water mark to its
    current resident size when "5" is written to /proc/self/clear_refs. False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as file:
            file.write("5")
        return True
    except OSError:
        return False


def current_peak_rss_mb() -> float:
    """Peak resident memory of this process since the last `reset_peak_rss` (else since it started), in MB:
    VmHWM of /proc/self/status, or ru_maxrss (KiB on Linux) where there is no /proc."""
    try:
        with open("/proc/self/status") as file:
            for line in file:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def tracks_to_boxes(tracks: Tracks, class_name: str, sample_token: str, submit_threshold: float,
                    id_prefix: str = "") -> list[TrackBox]:
    """Submission boxes of the kept POs with existence >= submit_threshold."""
    keep = tracks.existence.detach() >= submit_threshold
    if not bool(keep.any()):
        return []
    state = tracks.state[keep].detach().double().tolist()
    existence = tracks.existence[keep].detach().clamp(0.0, 1.0).tolist()
    ids, size = tracks.ids[keep].tolist(), tracks.size[keep].detach().tolist()
    height, yaw = tracks.height[keep].detach().tolist(), tracks.yaw[keep].detach().tolist()
    score = tracks.score[keep].detach().clamp(0.0, 1.0).tolist()
    return [
        TrackBox(sample_token=sample_token, translation=(s[0], s[1], h), size=tuple(sz),
                 rotation=yaw_to_quaternion(y), velocity=(s[2], s[3]), tracking_id=f"{id_prefix}{class_name}-{i}",
                 tracking_name=class_name, tracking_score=tracking_score(r, sc))
        for s, r, i, sz, h, y, sc in zip(state, existence, ids, size, height, yaw, score)
    ]


@dataclass
class TrackingStats:
    """Frames per second and peak resident memory of the tracking loop alone (all classes of a frame count as
    one frame; the memory peak is taken from the loop's start, its resident data included, where
    `reset_peak_rss` works, else from the process's start)."""

    frames: int = 0
    tracking_seconds: float = 0.0
    frame_seconds: list[float] = field(default_factory=list)
    peak_rss_mb: float = 0.0

    def as_dict(self) -> dict[str, float]:
        fps = self.frames / self.tracking_seconds if self.tracking_seconds > 0 else 0.0
        return {"frames": self.frames, "tracking_seconds": self.tracking_seconds, "frames_per_second": fps,
                "peak_rss_mb": self.peak_rss_mb}


def track_scenes(scenes: Iterable[tuple[str, list[Frame]]], tracker: MultiClassTracker,
                 submission: TrackingSubmission, submit_threshold: float = 0.01,
                 enhance_for: Callable[[Frame], Mapping] | None = None, progress: bool = True,
                 stats: TrackingStats | None = None) -> TrackingStats:
    """Track every scene from scratch (tracker reset per scene) and add the boxes to `submission`.

    `enhance_for(frame)` returns the per-class enhancement hooks of a frame (NEBP+), or None for plain BP.
    Only the tracker steps (with the networks' feature encoding for NEBP+) are timed, not loading and not
    building boxes.
    """
    stats = stats or TrackingStats()
    scenes = list(scenes)
    reset_peak_rss()
    bar = tqdm(scenes, desc="tracking scenes", unit="scene", disable=not progress)
    for scene_index, (scene_token, frames) in enumerate(bar):
        tracker.reset()
        for frame in frames:
            start = time.perf_counter()
            # inference_mode rather than no_grad: a third less overhead per tensor operation, which at the
            # Gaussian backend's sizes is most of the cost (measured 400 -> 620 frames/s).
            with torch.inference_mode():
                enhance = enhance_for(frame) if enhance_for is not None else None
                out = tracker.step(frame.detections, frame.timestamp, frame.ego_xy, enhance)
            elapsed = time.perf_counter() - start
            stats.frames += 1
            stats.tracking_seconds += elapsed
            stats.frame_seconds.append(elapsed)
            for class_name, tracks in out.items():
                submission.add(tracks_to_boxes(tracks, class_name, frame.sample_token, submit_threshold,
                                               id_prefix=f"{scene_index}-"))
        if progress:
            bar.set_postfix(fps=f"{stats.frames / max(stats.tracking_seconds, 1e-9):.1f}")
    stats.peak_rss_mb = max(stats.peak_rss_mb, current_peak_rss_mb())
    return stats
