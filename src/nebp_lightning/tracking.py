"""Running a tracker over the scenes of a split: Tracks -> submission boxes, stats of the tracking loop.

Shared by `eval.py`, validation during training and the benchmarks. Which POs become boxes, with which
tracking score, is the output policy's (`eval.output_policy.OutputPolicy`): by default every kept PO with
existence at least 1 % (not only the declared ones), so that the devkit's threshold sweep sees the whole
recall range.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import torch
from tqdm.auto import tqdm

from nebp_lightning.bp.params import ClassParams, scale_params
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import Frame
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.eval.submission import TrackingSubmission


def build_class_params(defaults: Mapping, per_class: Mapping | None = None,
                       estimated: Mapping[str, Mapping] | None = None,
                       classes: Iterable[str] = TRACKING_CLASSES, score_likelihood: bool = False,
                       scale: Mapping[str, float] | None = None) -> dict[str, ClassParams]:
    """Per-class parameters: config defaults, overridden by estimated values, overridden by explicit per-class
    config entries (what a user writes on the command line wins), then multiplied by the factors of `scale`
    (`tracker.scale`, `bp.params.scale_params`). The estimated score densities
    (`score_log_ratio`) enter only with score_likelihood (tracker.score_likelihood); without it BP uses the
    paper's measurement model."""
    per_class = per_class or {}
    estimated = {name: {k: v for k, v in dict(values).items() if score_likelihood or k != "score_log_ratio"}
                 for name, values in dict(estimated or {}).items() if isinstance(values, Mapping)}
    unknown = sorted(set(per_class) - set(classes))
    if unknown:
        raise ValueError(f"tracker.classes: unknown class(es) {unknown}; tracking classes: {list(classes)}")
    out = {}
    for name in classes:
        values = {**dict(defaults), **dict(estimated.get(name, {})), **dict(per_class.get(name) or {})}
        out[name] = scale_params(ClassParams.from_mapping(values, where=f"tracker parameters of class {name!r}"),
                                 scale)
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
    raise ValueError(f"tracker.backend must be 'particle' or 'gaussian', got {backend!r}")


def current_peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@dataclass
class TrackingStats:
    """Frames per second of the tracking loop alone (all classes of a frame count as one frame)."""

    frames: int = 0
    tracking_seconds: float = 0.0
    frame_seconds: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, float]:
        fps = self.frames / self.tracking_seconds if self.tracking_seconds > 0 else 0.0
        return {"frames": self.frames, "tracking_seconds": self.tracking_seconds, "frames_per_second": fps,
                "peak_rss_mb": current_peak_rss_mb()}


def track_scenes(scenes: Iterable[tuple[str, list[Frame]]], tracker: MultiClassTracker,
                 submission: TrackingSubmission, policy: OutputPolicy | None = None,
                 enhance_for: Callable[[Frame], Mapping] | None = None, progress: bool = True,
                 stats: TrackingStats | None = None) -> TrackingStats:
    """Track every scene from scratch (tracker reset per scene) and add the boxes of `policy` (default:
    `OutputPolicy()`) to `submission`.

    `enhance_for(frame)` returns the per-class enhancement hooks of a frame (NEBP+), or None for plain BP.
    Only the tracker steps (with the networks' feature encoding for NEBP+) are timed, not loading and not
    building boxes.
    """
    stats = stats or TrackingStats()
    policy = policy or OutputPolicy()
    scenes = list(scenes)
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
                submission.add(policy.submit(tracks, class_name, frame.sample_token, id_prefix=f"{scene_index}-"))
        if progress:
            bar.set_postfix(fps=f"{stats.frames / max(stats.tracking_seconds, 1e-9):.1f}")
    return stats
