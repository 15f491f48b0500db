"""Per-class BP tracker parameters estimated from a training split (detections against annotations).

The reference implementations estimate p_d, mu_FA, the measurement noise and the birth/survival model
per class from the training data (bp-mot.md, "Facts from the NEBP reference implementation"). The labels
are the loader's: a detection is true when the gated Hungarian matching gives it an annotation.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nebp_lightning.atomic import write_atomic
from nebp_lightning.bp.score import score_log_ratio_table
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import Frame
from nebp_lightning.errors import ConfigError

log = logging.getLogger(__name__)

MIN_SAMPLES = 20  # below this many samples of a quantity the tracker's default is kept for it


@dataclass
class _ClassCounts:
    frames: int = 0
    annotations_in_roi: int = 0
    detected_annotations_in_roi: int = 0
    false_alarms: int = 0
    birth_frames: int = 0  # frames after the first of a scene: where a new object can appear
    births: int = 0
    survived_steps: int = 0
    deaths: int = 0
    pos_residuals: list = field(default_factory=list)
    vel_residuals: list = field(default_factory=list)
    birth_velocities: list = field(default_factory=list)
    third_differences: list = field(default_factory=list)
    intervals: list = field(default_factory=list)
    true_scores: list = field(default_factory=list)
    false_scores: list = field(default_factory=list)


def _count_scene(frames: list[Frame], roi_half_width: float, counts: dict[str, _ClassCounts]) -> None:
    # instance -> {frame index: GroundTruthBox}, per class
    tracks: dict[str, dict[int, dict]] = {name: defaultdict(dict) for name in TRACKING_CLASSES}
    first_in_roi: dict[str, dict[int, int]] = {name: {} for name in TRACKING_CLASSES}
    for k, frame in enumerate(frames):
        ego = np.asarray(frame.ego_xy)
        for box in frame.ground_truth:
            tracks[box.tracking_name][box.instance][k] = box
        for name in TRACKING_CLASSES:
            c = counts[name]
            c.frames += 1
            boxes = {b.instance: b for b in frame.ground_truth if b.tracking_name == name}
            in_roi = {i for i, b in boxes.items() if np.all(np.abs(np.asarray(b.xy) - ego) <= roi_half_width)}
            dets = frame.detections[name]
            if dets.gt_instance is None:
                raise ConfigError(f"frame {frame.sample_token}: detections of {name} carry no labels; "
                                  f"parameter estimation needs a split with annotations")
            matched = [int(i) for i in dets.gt_instance.tolist()]
            detected = {i for i in matched if i >= 0}
            for i in in_roi:
                first_in_roi[name].setdefault(i, k)
            c.annotations_in_roi += len(in_roi)
            c.detected_annotations_in_roi += len(in_roi & detected)
            c.false_alarms += sum(1 for i in matched if i < 0)
            score = dets.score.numpy()
            c.true_scores.extend(score[dets.gt_instance.numpy() >= 0])
            c.false_scores.extend(score[dets.gt_instance.numpy() < 0])
            z = dets.z.numpy()
            for j, i in enumerate(matched):
                if i < 0:
                    continue
                b = boxes[i]
                c.pos_residuals.extend(z[j, :2] - np.asarray(b.xy))
                if all(math.isfinite(v) for v in b.velocity):
                    c.vel_residuals.extend(z[j, 2:] - np.asarray(b.velocity))
    last = len(frames) - 1
    for name in TRACKING_CLASSES:
        c = counts[name]
        c.birth_frames += last
        c.births += sum(1 for k in first_in_roi[name].values() if k > 0)
        for track in tracks[name].values():
            ks = sorted(track)
            c.survived_steps += ks[-1] - ks[0]
            c.deaths += int(ks[-1] < last)
            v = track[ks[0]].velocity
            if all(math.isfinite(x) for x in v):
                c.birth_velocities.extend(v)
            for a in ks:
                if all(a + d in track for d in (1, 2, 3)):
                    p = [np.asarray(track[a + d].xy) for d in range(4)]
                    c.third_differences.extend(p[3] - 3 * p[2] + 3 * p[1] - p[0])
    intervals = np.diff([f.timestamp for f in frames])
    for c in counts.values():
        c.intervals.extend(intervals)


def _rms(values: list, centred: bool) -> float:
    a = np.asarray(values, dtype=np.float64)
    return float(a.std() if centred else np.sqrt(np.mean(a * a)))


def _params_of(name: str, c: _ClassCounts, min_samples: int) -> dict[str, float]:
    dt = float(np.median(c.intervals)) if c.intervals else 0.5
    # quantity -> (sample count, estimate); estimates are clipped into ClassParams' valid ranges
    candidates = {
        "detection_prob": (c.annotations_in_roi,
                           lambda: min(max(c.detected_annotations_in_roi / c.annotations_in_roi, 1e-3), 1.0)),
        "clutter_mean": (c.frames, lambda: max(c.false_alarms / c.frames, 1e-3)),
        "meas_std_pos": (len(c.pos_residuals) // 2, lambda: max(_rms(c.pos_residuals, True), 1e-3)),
        "meas_std_vel": (len(c.vel_residuals) // 2, lambda: max(_rms(c.vel_residuals, True), 1e-3)),
        "birth_mean": (c.birth_frames, lambda: max(c.births / c.birth_frames, 1e-4)),
        "survival_prob": (c.survived_steps + c.deaths,
                          lambda: max(c.survived_steps / (c.survived_steps + c.deaths), 1e-3)),
        "birth_vel_std": (len(c.birth_velocities) // 2, lambda: max(_rms(c.birth_velocities, False), 1e-2)),
        # Piecewise-constant white jerk of std s (ConstantAcceleration): the third difference of positions is
        # dt^3 (j_{k-2} + 4 j_{k-1} + j_k) / 6, of variance s^2 dt^6 / 2.
        "driving_noise_std": (len(c.third_differences) // 2,
                              lambda: max(math.sqrt(2.0) * _rms(c.third_differences, False) / dt**3, 1e-2)),
    }
    candidates["score_log_ratio"] = (min(len(c.true_scores), len(c.false_scores)),
                                     lambda: score_log_ratio_table(np.asarray(c.true_scores), np.asarray(c.false_scores)))
    params, skipped = {}, []
    for key, (count, estimate) in candidates.items():
        if count >= min_samples and (key != "detection_prob" or c.annotations_in_roi > 0):
            value = estimate()
            params[key] = list(value) if isinstance(value, tuple) else float(value)
        else:
            skipped.append(f"{key} ({count} samples)")
    if skipped:
        log.warning("class %s: fewer than %d samples, keeping the tracker defaults for %s",
                    name, min_samples, ", ".join(skipped))
    return params


def estimate_from_frames(scenes: list[list[Frame]], roi_half_width: float = 54.0,
                         min_samples: int = MIN_SAMPLES) -> dict[str, dict[str, float]]:
    """Per-class ClassParams field values from labelled scenes (lists of frames in time order).

    detection_prob: detected annotations / annotations in the ROI; clutter_mean: unmatched detections per
    frame; meas_std_pos / meas_std_vel: std of matched detection minus annotation, x and y pooled;
    birth_mean: annotated objects entering the ROI for the first time in the scene, per frame (the first
    frame of a scene excluded: everything is new there);
    survival_prob: the maximum-likelihood p_s of geometric annotation lifetimes (tracks still present at
    the end of a scene are censored); birth_vel_std: RMS velocity of annotations at their first appearance;
    driving_noise_std: white-jerk std from third differences of annotation positions; score_log_ratio: the
    log ratio of the score histograms of matched and unmatched detections (`bp.score`). A quantity with fewer
    than `min_samples` samples is left out (the tracker's default applies) with a logged warning.
    """
    counts = {name: _ClassCounts() for name in TRACKING_CLASSES}
    for frames in scenes:
        if frames:
            _count_scene(frames, roi_half_width, counts)
    params = {name: _params_of(name, counts[name], min_samples) for name in TRACKING_CLASSES}
    for name, values in params.items():
        log.info("estimated parameters of %s: %s", name,
                 {k: (round(v, 4) if isinstance(v, float) else v) for k, v in values.items()})
    return params


def estimate_class_params(source, min_samples: int = MIN_SAMPLES) -> dict[str, dict[str, float]]:
    """Per-class ClassParams field values estimated from a NuScenesSource with annotations and detections.

    See `estimate_from_frames` for the estimators.
    """
    if source.detections_path is None:
        raise ConfigError(f"{source!r}: parameter estimation needs detections (data.train_detections)")
    if not source.has_annotations:
        raise ConfigError(f"{source!r}: split {source.split!r} has no annotations; parameters cannot be estimated")
    return estimate_from_frames([source.frames(s) for s in source.scene_tokens], source.roi_half_width,
                                min_samples)


def _plain_value(value):
    if value is None or isinstance(value, (str, bool)):  # a switch (ClassParams.lazy_births) stays true / false
        return value
    if isinstance(value, dict):
        return {str(k): _plain_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [float(v) for v in value]
    return int(value) if isinstance(value, int) and not isinstance(value, bool) else float(value)


def save_class_params(params: dict[str, dict[str, float]], path: str | Path,
                      header: str = "Per-class BP tracker parameters estimated by nebp_lightning.data.estimate") -> Path:
    """Write {class: {field: value}} as YAML (or JSON for a .json path), readable by bp.params.load_class_params;
    values are numbers, lists of numbers, strings or null, and a section such as `input_stage` nests one level
    deeper. `header` is the YAML file's first comment line."""
    import json

    import yaml

    plain = {str(name): {str(k): _plain_value(v) for k, v in values.items()} for name, values in params.items()}
    if Path(path).suffix == ".json":
        return write_atomic(path, json.dumps(plain, indent=2, sort_keys=True) + "\n")
    return write_atomic(path, f"# {header}\n" + yaml.safe_dump(plain, sort_keys=True))
