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
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import Frame
from nebp_lightning.errors import ConfigError

log = logging.getLogger(__name__)

MIN_SAMPLES = 20  # below this many samples of a quantity the tracker's default is kept for it
OUTLIER_MIN_SAMPLES = 200  # a mixture of three components needs more than a mean
OUTLIER_RADIUS = 5.0  # m: how far from its annotation the outlier fit looks for the object's box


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
    wide_residuals: list = field(default_factory=list)  # [2] each: annotation to its nearest box (outlier fit)
    wide_unmatched: list = field(default_factory=list)  # whether that box is unmatched (a labelled false alarm)
    vel_residuals: list = field(default_factory=list)
    birth_velocities: list = field(default_factory=list)
    third_differences: list = field(default_factory=list)
    intervals: list = field(default_factory=list)


def _count_scene(frames: list[Frame], roi_half_width: float, counts: dict[str, _ClassCounts],
                 outliers: bool = False) -> None:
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
            z = dets.z.numpy()
            if outliers:
                _nearest_boxes(z[:, :2], np.asarray(matched), [(i, boxes[i].xy) for i in sorted(in_roi)], c)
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


def _nearest_boxes(det_xy: np.ndarray, matched: np.ndarray, annotations: list, c: _ClassCounts) -> None:
    """For each annotation (instance, xy) the residual to its nearest box within OUTLIER_RADIUS among those
    matched to it or to none: its own box, or a box of it displaced past the labelling gate."""
    if not (len(det_xy) and annotations):
        return
    instances = np.array([i for i, _ in annotations])
    residual = det_xy[None, :, :] - np.array([xy for _, xy in annotations], dtype=np.float64)[:, None, :]
    dist = np.hypot(residual[..., 0], residual[..., 1])
    allowed = (matched[None, :] == instances[:, None]) | (matched[None, :] < 0)
    dist = np.where(allowed & (dist <= OUTLIER_RADIUS), dist, np.inf)
    nearest = dist.argmin(1)
    for a, j in enumerate(nearest):
        if np.isfinite(dist[a, j]):
            c.wide_residuals.append(residual[a, j])
            c.wide_unmatched.append(bool(matched[j] < 0))


def fit_outlier_mixture(residuals: np.ndarray, radius: float = OUTLIER_RADIUS) -> dict[str, float]:
    """Maximum-likelihood scale mixture of the position residuals [N, 2] (all within `radius`).

    The model of `models.PositionVelocityMeasurement` plus clutter, each truncated to the disk of `radius`:
    p(r) = a N(r; 0, s^2 I) / P(s) + b N(r; 0, (k s)^2 I) / P(k s) + c / (pi radius^2), a + b + c = 1,
    P(sigma) = 1 - exp(-radius^2 / (2 sigma^2)) the disk's mass. Returns meas_std_pos s, outlier_scale k,
    outlier_prob w = (b / P(k s)) / (a / P(s) + b / P(k s)) (the untruncated share of object boxes that are
    outliers) and, for the labelled false alarms among the residuals, `responsibility`, the function giving
    each residual's probability of being its object's box (either component)."""
    from scipy.optimize import minimize

    r2 = np.einsum("ij,ij->i", residuals, residuals)
    log_clutter = -math.log(math.pi * radius**2)

    def disk_mass(sigma):
        """P(sigma): the mass of N(0, sigma^2 I) on the disk."""
        return -math.expm1(-radius**2 / (2.0 * sigma**2))

    def components(theta):
        """(s, k, log (a, b, c), log of each component's weighted density [3, N]) of the parameters theta =
        (log s, log(k - 1), log a / c, log b / c)."""
        s, k = math.exp(theta[0]), 1.0 + math.exp(theta[1])
        log_weights = np.array([theta[2], theta[3], 0.0])
        log_weights = log_weights - np.logaddexp.reduce(log_weights)
        terms = [log_w - r2 / (2.0 * sigma**2) - math.log(2.0 * math.pi * sigma**2)
                 - math.log(disk_mass(sigma))
                 for sigma, log_w in ((s, log_weights[0]), (k * s, log_weights[1]))]
        return s, k, log_weights, np.stack(terms + [np.full_like(r2, log_weights[2] + log_clutter)])

    def negative_log_likelihood(theta):
        return -float(np.logaddexp.reduce(components(theta)[3], axis=0).sum())

    inside = r2 <= 4.0
    s0 = math.sqrt(max(r2[inside].mean() / 2.0, 1e-6)) if inside.any() else 0.5
    theta0 = np.array([math.log(s0), math.log(3.0), math.log(0.9 / 0.02), math.log(0.08 / 0.02)])
    theta = minimize(negative_log_likelihood, theta0, method="Nelder-Mead",
                     options=dict(xatol=1e-4, fatol=1e-6, maxiter=4000)).x
    s, k, log_weights, terms = components(theta)
    a, b = math.exp(log_weights[0]) / disk_mass(s), math.exp(log_weights[1]) / disk_mass(k * s)

    def responsibility(points):
        t = terms[:, points]
        return np.exp(np.logaddexp(t[0], t[1]) - np.logaddexp.reduce(t, axis=0))

    return dict(meas_std_pos=s, outlier_scale=k, outlier_prob=b / (a + b), responsibility=responsibility)


def _outlier_params(c: _ClassCounts, params: dict) -> dict[str, float]:
    """meas_std_pos, outlier_prob and outlier_scale of `fit_outlier_mixture`; detection_prob and clutter_mean
    moved by the expected number of labelled false alarms that are displaced boxes of their object."""
    fit = fit_outlier_mixture(np.asarray(c.wide_residuals, dtype=np.float64))
    unmatched = np.flatnonzero(np.asarray(c.wide_unmatched))
    displaced = float(fit.pop("responsibility")(unmatched).sum())
    out = {k: float(v) for k, v in fit.items()}
    out["outlier_scale"] = max(out["outlier_scale"], 1.0)
    out["outlier_prob"] = min(out["outlier_prob"], 0.99)
    if "detection_prob" in params and c.annotations_in_roi:
        out["detection_prob"] = min(max((c.detected_annotations_in_roi + displaced) / c.annotations_in_roi, 1e-3), 1.0)
    if "clutter_mean" in params:
        out["clutter_mean"] = max((c.false_alarms - displaced) / c.frames, 1e-3)
    return out


def _rms(values: list, centred: bool) -> float:
    a = np.asarray(values, dtype=np.float64)
    return float(a.std() if centred else np.sqrt(np.mean(a * a)))


def _params_of(name: str, c: _ClassCounts, min_samples: int, outliers: bool = False) -> dict[str, float]:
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
    params, skipped = {}, []
    for key, (count, estimate) in candidates.items():
        if count >= min_samples and (key != "detection_prob" or c.annotations_in_roi > 0):
            value = estimate()
            params[key] = float(value)
        else:
            skipped.append(f"{key} ({count} samples)")
    if outliers:
        if len(c.wide_residuals) >= OUTLIER_MIN_SAMPLES:
            params.update(_outlier_params(c, params))
        else:
            skipped.append(f"outlier_prob, outlier_scale ({len(c.wide_residuals)} samples, "
                           f"{OUTLIER_MIN_SAMPLES} needed)")
    if skipped:
        log.warning("class %s: fewer than %d samples, keeping the tracker defaults for %s",
                    name, min_samples, ", ".join(skipped))
    return params


def estimate_from_frames(scenes: list[list[Frame]], roi_half_width: float = 54.0,
                         min_samples: int = MIN_SAMPLES, outliers: bool = False) -> dict[str, dict[str, float]]:
    """Per-class ClassParams field values from labelled scenes (lists of frames in time order).

    detection_prob: detected annotations / annotations in the ROI; clutter_mean: unmatched detections per
    frame; meas_std_pos / meas_std_vel: std of matched detection minus annotation, x and y pooled;
    birth_mean: annotated objects entering the ROI for the first time in the scene, per frame (the first
    frame of a scene excluded: everything is new there);
    survival_prob: the maximum-likelihood p_s of geometric annotation lifetimes (tracks still present at
    the end of a scene are censored); birth_vel_std: RMS velocity of annotations at their first appearance;
    driving_noise_std: white-jerk std from third differences of annotation positions. A quantity with fewer
    than `min_samples` samples is left out (the tracker's default applies) with a logged warning.
    outliers (`tracker.estimate_outliers`, not in the paper): meas_std_pos, outlier_prob and outlier_scale of the
    scale-mixture noise from each annotation's nearest box within OUTLIER_RADIUS (`fit_outlier_mixture`); the
    displaced boxes among the labelled false alarms then count as detections in detection_prob and not as
    clutter in clutter_mean.
    """
    counts = {name: _ClassCounts() for name in TRACKING_CLASSES}
    for frames in scenes:
        if frames:
            _count_scene(frames, roi_half_width, counts, outliers)
    params = {name: _params_of(name, counts[name], min_samples, outliers) for name in TRACKING_CLASSES}
    for name, values in params.items():
        log.info("estimated parameters of %s: %s", name,
                 {k: (round(v, 4) if isinstance(v, float) else v) for k, v in values.items()})
    return params


def estimate_class_params(source, min_samples: int = MIN_SAMPLES, outliers: bool = False) -> dict[str, dict[str, float]]:
    """Per-class ClassParams field values estimated from a NuScenesSource with annotations and detections.

    See `estimate_from_frames` for the estimators.
    """
    if source.detections_path is None:
        raise ConfigError(f"{source!r}: parameter estimation needs detections (data.train_detections)")
    if not source.has_annotations:
        raise ConfigError(f"{source!r}: split {source.split!r} has no annotations; parameters cannot be estimated")
    return estimate_from_frames([source.frames(s) for s in source.scene_tokens], source.roi_half_width,
                                min_samples, outliers)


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
