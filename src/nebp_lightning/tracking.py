"""Running a tracker over the scenes of a split: Tracks -> submission boxes, stats of the tracking loop.

Shared by `eval.py`, validation during training and the benchmarks. Which POs become boxes, with which
tracking score, is the output policy's (`eval.output_policy.OutputPolicy`): by default every kept PO with
existence at least 1 % (not only the declared ones), so that the devkit's threshold sweep sees the whole
recall range.
"""

from __future__ import annotations

import multiprocessing
import resource
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import torch

from nebp_lightning.bp.params import ClassParams, scale_params
from nebp_lightning.bp.scene_batch import SceneBatchTracker, track_in_slots
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import Frame
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.eval.submission import TrackingSubmission
from nebp_lightning.progress import bar


# ClassParams fields that only one backend reads (the Gaussian backend has no particles); conf/tracker/base.yaml
# has them null, the backend's own file sets them.
BACKEND_ONLY_PARAMS = {"particle": ("num_particles", "rejuvenation_ess", "lazy_births")}
BACKENDS = ("particle", "gaussian")  # tracker.backend (make_tracker)


def ignored_params(backend: str | None) -> dict[str, str]:
    """The ClassParams fields that `backend` does not read -> the backend that does."""
    return {name: owner for owner, names in BACKEND_ONLY_PARAMS.items() if owner != backend for name in names}


def check_backend_params(tracker_cfg: Mapping) -> None:
    """A value for a parameter the selected backend does not read is an error naming the backend (it would
    change nothing: `tracker.params.num_particles=10000` without tracker=particle)."""
    backend = tracker_cfg.get("backend")
    sections = [("params", tracker_cfg.get("params")), ("scale", tracker_cfg.get("scale"))]
    sections += [(f"classes.{name}", values) for name, values in (tracker_cfg.get("classes") or {}).items()]
    for where, values in sections:
        for name, owner in ignored_params(backend).items():
            if (values or {}).get(name) is not None:
                raise ConfigError(f"tracker.{where}.{name}={values[name]!r}: the {backend} backend (tracker={backend}) "
                                  f"does not read it, it is a setting of tracker={owner}: select tracker={owner}, "
                                  f"or drop it")


def build_class_params(defaults: Mapping, per_class: Mapping | None = None,
                       estimated: Mapping[str, Mapping] | None = None,
                       classes: Iterable[str] = TRACKING_CLASSES,
                       scale: Mapping[str, float] | None = None) -> dict[str, ClassParams]:
    """Per-class parameters: config defaults, overridden by estimated values, overridden by explicit per-class
    config entries (what a user writes on the command line wins), then multiplied by the factors of `scale`
    (`tracker.scale`, `bp.params.scale_params`)."""
    only = {name for names in BACKEND_ONLY_PARAMS.values() for name in names}  # null: the backend does not read it
    defaults = {k: v for k, v in dict(defaults).items() if not (k in only and v is None)}
    per_class = {name: {k: v for k, v in dict(values or {}).items() if not (k in only and v is None)}
                 for name, values in dict(per_class or {}).items()}
    estimated = {name: dict(values) for name, values in dict(estimated or {}).items() if isinstance(values, Mapping)}
    unknown = sorted(set(per_class) - set(classes))
    if unknown:
        raise ConfigError(f"tracker.classes: unknown class(es) {unknown}; tracking classes: {list(classes)}")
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


AUTO_SCENE_BATCH = 32  # eval.scene_batch=auto with the Gaussian backend (scripts/bench_scale.py, docs/benchmark.md)


def check_scene_batch(scene_batch, networks: bool = False, backend: str | None = "gaussian") -> int:
    """The scenes per step of eval.scene_batch: a positive integer, 1 with networks (NEBP+ steps class by
    class), or "auto": AUTO_SCENE_BATCH for the Gaussian BP (its tracks do not depend on the batch), else 1
    (the particle backend's random stream would, so it batches only when asked)."""
    if scene_batch == "auto":
        return AUTO_SCENE_BATCH if backend == "gaussian" and not networks else 1
    if not is_positive_integer(scene_batch):
        raise ConfigError(f"eval.scene_batch must be a positive integer or auto, got {scene_batch!r}")
    if networks and scene_batch > 1:
        raise ConfigError(f"eval.scene_batch={scene_batch}: scenes step together only in BP without networks "
                          "(the networks' hooks see one scene at a time); use eval.scene_batch=1 or auto with a "
                          "checkpoint")
    return int(scene_batch)


def track_scenes(scenes: Iterable[tuple[str, list[Frame]]], tracker: MultiClassTracker,
                 submission: TrackingSubmission, policy: OutputPolicy | None = None,
                 enhance_for: Callable[[Frame], Mapping] | None = None, progress: bool = True,
                 stats: TrackingStats | None = None, first_index: int = 0, scene_batch: int = 1) -> TrackingStats:
    """Track every scene from scratch (tracker reset per scene) and add the boxes of `policy` (default:
    `OutputPolicy()`) to `submission`.

    `enhance_for(frame)` returns the per-class enhancement hooks of a frame (NEBP+), or None for plain BP.
    Only the tracker steps (with the networks' feature encoding for NEBP+) are timed, not loading and not
    building boxes. Track ids are prefixed by the scene's index in the split (first_index for the first scene).
    scene_batch > 1 (BP only): that many scenes step together as one program (`bp.scene_batch`); the boxes
    are the same up to rounding (Gaussian backend), and each frame's time is its share of its batched step.
    """
    stats = stats or TrackingStats()
    policy = policy or OutputPolicy()
    scenes = list(scenes)
    reset_peak_rss()
    if check_scene_batch(scene_batch, enhance_for is not None) > 1 and tracker._batched:
        return _track_scene_batches(scenes, tracker, submission, policy, progress, stats, first_index, scene_batch)
    scene_bar = bar(scenes, "tracking scenes", unit="scene", enabled=progress)
    for scene_index, (scene_token, frames) in enumerate(scene_bar, start=first_index):
        tracker.reset()
        for frame in frames:
            start = time.perf_counter()
            # inference_mode rather than no_grad: less overhead per tensor operation, which at the Gaussian
            # backend's sizes is most of the cost.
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
            scene_bar.set_postfix(fps=f"{stats.frames / max(stats.tracking_seconds, 1e-9):.1f}", refresh=False)
    stats.peak_rss_mb = max(stats.peak_rss_mb, current_peak_rss_mb())
    return stats


def _track_scene_batches(scenes: list[tuple[str, list[Frame]]], tracker: MultiClassTracker,
                         submission: TrackingSubmission, policy: OutputPolicy, progress: bool, stats: TrackingStats,
                         first_index: int, slots: int) -> TrackingStats:
    """`track_scenes` with `slots` scenes at a time in a `SceneBatchTracker`."""
    slots = max(1, min(slots, len(scenes)))  # no slot that no scene would fill
    batch = SceneBatchTracker(tracker, slots)
    frames_of = [frames for _, frames in scenes]
    scene_bar = bar(total=len(scenes), iterable=None, desc="tracking scenes", unit="scene", enabled=progress)
    for schedule in track_in_slots(frames_of, slots):
        frames = {slot: frames_of[scene][index] for slot, (scene, index) in schedule.items()}
        start = time.perf_counter()
        with torch.inference_mode():
            for slot, (_, index) in schedule.items():
                if index == 0:
                    batch.start(slot)
            out = batch.step(frames)
        elapsed = time.perf_counter() - start
        stats.frames += len(frames)
        stats.tracking_seconds += elapsed
        stats.frame_seconds.extend([elapsed / len(frames)] * len(frames))
        for slot, (scene, index) in schedule.items():
            for class_name, tracks in out[slot].items():
                submission.add(policy.submit(tracks, class_name, frames[slot].sample_token,
                                             id_prefix=f"{first_index + scene}-"))
            if index == len(frames_of[scene]) - 1:
                with torch.inference_mode():
                    batch.release(slot)
                scene_bar.update(1)
        if progress:
            scene_bar.set_postfix(fps=f"{stats.frames / max(stats.tracking_seconds, 1e-9):.1f}", refresh=False)
    scene_bar.update(len(scenes) - scene_bar.n)  # scenes without frames
    scene_bar.close()
    stats.peak_rss_mb = max(stats.peak_rss_mb, current_peak_rss_mb())
    return stats


class _Boxes(list):
    """A submission stand-in for a worker process: the boxes in the order they were added."""

    def add(self, boxes: Iterable) -> None:
        self.extend(boxes)


_WORKER_INPUTS: tuple | None = None  # (source, tracker, policy, enhance_for, scene_batch), set before the fork


def _track_scenes_in_worker(indices: range) -> tuple[list, TrackingStats]:
    source, tracker, policy, enhance_for, scene_batch = _WORKER_INPUTS
    boxes = _Boxes()
    scenes = [(source.scene_tokens[index], source.frames(source.scene_tokens[index])) for index in indices]
    stats = track_scenes(scenes, tracker, boxes, policy, enhance_for, progress=False, first_index=indices[0],
                         scene_batch=scene_batch)
    return list(boxes), stats


def _init_worker(threads: int) -> None:
    torch.set_num_threads(threads)


def is_positive_integer(value) -> bool:
    """A config value that is a whole number >= 1 (1.0 too; not a boolean, not a string)."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and int(value) == value and value >= 1


def check_processes(processes) -> None:
    """eval.processes must be a positive integer (a ConfigError naming it otherwise)."""
    if not is_positive_integer(processes):
        raise ConfigError(f"eval.processes must be a positive integer, got {processes!r}")


def track_split(source, tracker: MultiClassTracker, submission: TrackingSubmission, policy: OutputPolicy,
                enhance_for: Callable[[Frame], Mapping] | None = None, progress: bool = True,
                processes: int = 1, scene_batch: int = 1) -> TrackingStats:
    """Build the frames of every scene of `source` (a NuScenesSource) and track them (`track_scenes`, with
    scene_batch scenes stepping together).

    processes > 1: the scenes are spread over that many forked worker processes, each tracking whole scenes
    with its copy of the tracker, networks and data; the boxes are gathered in scene order, so the submission
    is the one of a single process for the Gaussian backend (deterministic), and equal in distribution for the
    particle backend (a worker's random stream starts from the parent's state at its first scene). In the
    stats, tracking_seconds is the sum over the workers (frames_per_second stays a per-process figure) and
    peak_rss_mb the largest worker's. CPU only: a CUDA context does not survive fork.
    """
    check_processes(processes)
    tokens = list(source.scene_tokens)
    if processes == 1 or len(tokens) <= 1:
        scenes = [(token, source.frames(token)) for token in
                  bar(tokens, "building frames (ROI, input stage, labels)", unit="scene", enabled=progress)]
        return track_scenes(scenes, tracker, submission, policy, enhance_for=enhance_for, progress=progress,
                            scene_batch=scene_batch)
    if tracker.device.type != "cpu":
        raise ConfigError(f"eval.processes={processes} forks CPU worker processes; the tracker is on "
                          f"{tracker.device} (use eval.processes=1 on a GPU)")
    if "fork" not in multiprocessing.get_all_start_methods():
        raise ConfigError(f"eval.processes={processes} needs the 'fork' start method, which this platform lacks")
    global _WORKER_INPUTS
    _WORKER_INPUTS = (source, tracker, policy, enhance_for, scene_batch)
    stats = TrackingStats()
    chunks = [range(start, min(start + scene_batch, len(tokens))) for start in range(0, len(tokens), scene_batch)]
    try:
        context = multiprocessing.get_context("fork")
        with context.Pool(min(int(processes), len(chunks)), initializer=_init_worker,
                          initargs=(torch.get_num_threads(),)) as pool:
            results = pool.imap(_track_scenes_in_worker, chunks)
            for boxes, scene_stats in bar(results, f"tracking scenes ({processes} processes)",
                                          unit=f"{scene_batch} scenes" if scene_batch > 1 else "scene",
                                          enabled=progress, total=len(chunks)):
                submission.add(boxes)
                stats.frames += scene_stats.frames
                stats.tracking_seconds += scene_stats.tracking_seconds
                stats.frame_seconds.extend(scene_stats.frame_seconds)
                stats.peak_rss_mb = max(stats.peak_rss_mb, scene_stats.peak_rss_mb)
    finally:
        _WORKER_INPUTS = None
    return stats
