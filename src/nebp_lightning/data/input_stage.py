"""The input stage: the one place between a detection-results file and BP where boxes are filtered.

A real detector's file holds up to 500 boxes per sample, most of them a low-score tail (other-class
hypotheses at one place, shifted copies, background boxes). Model-based trackers on nuScenes filter them
first (CenterPoint's tracker, SimpleTrack, Poly-MOT); so does every command here, training and evaluation
alike, per sample and per tracking class, in this order:

1. score threshold: boxes with detection_score < score_threshold are dropped;
2. non-maximum suppression within the class (CenterPoint's centre-distance NMS): in decreasing score order a
   box is kept unless a kept box of its class lies within nms_radius (m) of its centre;
3. across classes: a box is dropped if a box of another class that survived steps 1-2 with a higher score
   lies within cross_nms_radius (m) of its centre (the same object reported as two classes);
4. a cap: at most max_boxes boxes of the class per sample, the highest-scored ones.
A radius of 0 switches that step off. `InputStage.off()` passes everything through.

The settings are estimated per class from a labelled train split (`estimate_input_stage`) and saved in
`class_params.yaml` under `input_stage`. Every estimate trades removed false alarms against removed true
detections with one rule: a removed true detection (one that the gated Hungarian matching of the loader
pairs with an annotation) counts as `true_detection_cost` removed false alarms, and the setting that removes
the most net cost wins. The score threshold is the score t maximising F(t) - cost T(t), with F(t) and T(t)
the false and true detections scored below t; each radius, from a grid, maximises (F0 - F(r)) - cost (T0 - T(r))
with T the annotations that keep a detection inside their gate (the box that survives an NMS may take
the match of the one it suppressed) and F the other boxes left; max_boxes is twice the
largest number of annotations of the class in the ROI of a train frame, at least 20.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, fields
from typing import Iterable, Mapping

import numpy as np
import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections, Frame
from nebp_lightning.data.labels import annotation_gate, label_detections
from nebp_lightning.errors import ConfigError

log = logging.getLogger(__name__)

INPUT_STAGE_KEY = "input_stage"  # its section in class_params.yaml / a tracker.params_file
RADIUS_GRID: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
MAX_ESTIMATION_FRAMES = 2000  # frames of the train split the radii are estimated on (evenly spread)


@dataclass(frozen=True)
class ClassInputStage:
    """Input-stage settings of one class (see the module docstring): score_threshold in [0, 1]; nms_radius,
    cross_nms_radius in metres (0: off); max_boxes per sample, a positive integer."""

    score_threshold: float = 0.0
    nms_radius: float = 0.0
    cross_nms_radius: float = 0.0
    max_boxes: int = 500

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"input_stage.{f.name} must be a finite number, got {value!r}")
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ConfigError(f"input_stage.score_threshold must lie in [0, 1], got {self.score_threshold!r}")
        for name in ("nms_radius", "cross_nms_radius"):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"input_stage.{name} must be non-negative, got {getattr(self, name)!r}")
        if int(self.max_boxes) != self.max_boxes or self.max_boxes < 1:
            raise ConfigError(f"input_stage.max_boxes must be a positive integer, got {self.max_boxes!r}")
        object.__setattr__(self, "max_boxes", int(self.max_boxes))


def greedy_nms(close: np.ndarray) -> np.ndarray:
    """[J] bool kept by greedy NMS of boxes in decreasing score order; close [J, J]: pairs within the radius."""
    kept = np.ones(close.shape[0], dtype=bool)
    for k in range(len(kept)):
        if kept[k]:
            kept[k + 1:] &= ~close[k, k + 1:]
    return kept


def beaten_across_classes(xy: np.ndarray, score: np.ndarray, other_xy: np.ndarray, other_score: np.ndarray,
                          radius: float) -> np.ndarray:
    """[J] bool: a box of another class (other_xy [M, 2], other_score [M]) with a higher score lies within
    radius of box j (step 3)."""
    if radius <= 0.0 or not len(other_score) or not len(score):
        return np.zeros(len(score), dtype=bool)
    close = ((xy[:, None, :] - other_xy[None, :, :]) ** 2).sum(-1) < radius * radius
    return (close & (other_score[None, :] > score[:, None])).any(1)


def _nms_keep(xy: np.ndarray, score: np.ndarray, radius: float) -> np.ndarray:
    """Indices kept by greedy centre-distance NMS (decreasing score, ties by index), in score order."""
    order = np.argsort(-score, kind="stable")
    if radius <= 0.0 or len(order) < 2:
        return order
    xy = xy[order]
    return order[greedy_nms(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1) < radius * radius)]


@dataclass
class InputStage:
    """Per-class input-stage settings; `apply` filters the detections of one sample (all classes)."""

    classes: dict[str, ClassInputStage]

    @staticmethod
    def off() -> "InputStage":
        return InputStage({name: ClassInputStage() for name in TRACKING_CLASSES})

    def apply(self, detections: Mapping[str, ClassDetections]) -> dict[str, ClassDetections]:
        """The detections of one sample after steps 1-4 (labels, when present, are dropped: relabel after)."""
        default = ClassInputStage()
        columns = {name: (d.z[:, :2].numpy(), d.score.numpy()) for name, d in detections.items()}
        survivors = {}
        for name, (xy, score) in columns.items():
            stage = self.classes.get(name, default)
            index = np.flatnonzero(score >= stage.score_threshold)
            survivors[name] = index[_nms_keep(xy[index], score[index], stage.nms_radius)]
        if any(self.classes.get(n, default).cross_nms_radius > 0.0 for n in detections):
            every = [(columns[n][0][i], columns[n][1][i], np.full(len(i), k)) for k, (n, i) in enumerate(survivors.items())]
            all_xy, all_score, all_class = (np.concatenate(c) for c in zip(*every))
        out = {}
        for k, (name, dets) in enumerate(detections.items()):
            stage = self.classes.get(name, default)
            index = survivors[name]
            if stage.cross_nms_radius > 0.0 and len(index):
                other = all_class != k
                index = index[~beaten_across_classes(columns[name][0][index], columns[name][1][index],
                                                     all_xy[other], all_score[other], stage.cross_nms_radius)]
            index = index[: stage.max_boxes]  # survivors are in decreasing score order
            selected = dets.select(torch.from_numpy(np.sort(index)))
            selected.is_true, selected.gt_instance = None, None
            out[name] = selected
        return out

    @classmethod
    def from_config(cls, stage_cfg: Mapping | None, values: Mapping | None) -> "InputStage | None":
        """The stage of an `input_stage` config over per-class `values` (estimated, from a params file or a
        checkpoint): its non-null fields for every class, then `classes`; None when the config switches it off."""
        if not stage_cfg or not stage_cfg.get("enabled", True):
            return None
        overrides = {f.name: stage_cfg.get(f.name) for f in fields(ClassInputStage)}
        return cls.from_mapping(values, overrides, stage_cfg.get("classes"))

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {name: asdict(s) for name, s in self.classes.items()}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Mapping] | None, overrides: Mapping | None = None,
                     per_class: Mapping[str, Mapping] | None = None) -> "InputStage":
        """Settings per class: pass-through defaults < `values` (estimated or a params file) < `overrides`
        (non-null values for every class) < `per_class` (class -> field -> value)."""
        values, overrides, per_class = dict(values or {}), dict(overrides or {}), dict(per_class or {})
        known = {f.name for f in fields(ClassInputStage)}
        unknown_classes = sorted(set(per_class) - set(TRACKING_CLASSES))
        if unknown_classes:
            raise ConfigError(f"input_stage.classes: unknown class(es) {unknown_classes}; tracking classes: "
                              f"{list(TRACKING_CLASSES)}")
        out = {}
        for name in TRACKING_CLASSES:
            merged = {**dict(values.get(name) or {}), **{k: v for k, v in overrides.items() if v is not None},
                      **dict(per_class.get(name) or {})}
            unknown = sorted(set(merged) - known)
            if unknown:
                raise ConfigError(f"input_stage of class {name!r}: unknown setting(s) {unknown}; "
                                  f"known: {sorted(known)}")
            out[name] = ClassInputStage(**merged)
        return cls(out)


@dataclass
class _ClassFrame:
    """One class of one train frame as the estimator needs it: boxes above the score threshold (xy [J, 2],
    score [J], in decreasing score order), their distances [J, J], and which lie inside which annotation's
    gate [J, G]."""

    xy: np.ndarray
    score: np.ndarray
    dist: np.ndarray
    inside: np.ndarray

    @staticmethod
    def of(dets: ClassDetections, frame: Frame, name: str, threshold: float) -> "_ClassFrame":
        score = dets.score.numpy()
        index = np.flatnonzero(score >= threshold)
        index = index[np.argsort(-score[index], kind="stable")]
        xy = dets.z[:, :2].numpy()[index]
        boxes = [b for b in frame.ground_truth if b.tracking_name == name]
        gt_xy = np.array([b.xy for b in boxes], dtype=float).reshape(-1, 2)
        gate = annotation_gate(np.array([b.size for b in boxes], dtype=float).reshape(-1, 3))
        inside = np.linalg.norm(xy[:, None, :] - gt_xy[None, :, :], axis=-1) <= gate[None, :]
        dist = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
        return _ClassFrame(xy, score[index], dist, inside)

    def nms(self, radius: float) -> np.ndarray:
        """[J] bool kept by greedy NMS (the boxes are in decreasing score order)."""
        return greedy_nms(self.dist < radius) if radius > 0.0 else np.ones(len(self.score), dtype=bool)

    def counts(self, kept: np.ndarray) -> tuple[int, int]:
        """(true, false) among the kept boxes: true = annotations with a kept box inside their gate (the
        size of the gated matching when no two annotations compete for one box)."""
        true = int(self.inside[kept].any(0).sum())
        return true, int(kept.sum()) - true


def _labelled(dets: ClassDetections, frame: Frame, name: str) -> np.ndarray:
    """[J] bool: matched to an annotation of the class by the loader's gated Hungarian matching."""
    return label_detections(dets, frame.ground_truth, name).is_true.numpy()


def _best_threshold(scores: np.ndarray, is_true: np.ndarray, cost: float) -> float:
    """The score t maximising F(t) - cost T(t) (F, T: false and true detections scored below t); 0 when no
    threshold removes a net cost."""
    if len(scores) == 0:
        return 0.0
    order = np.argsort(scores, kind="stable")
    s, t = scores[order], is_true[order]
    gain = np.cumsum(np.where(t, -cost, 1.0))  # removing the k+1 lowest boxes
    # a threshold can only fall between distinct scores: the gain at the last box of each run of equal scores
    last = np.append(s[1:] != s[:-1], True)
    gain = np.where(last, gain, -np.inf)
    k = int(np.argmax(gain))
    if gain[k] <= 0.0:
        return 0.0
    return float(s[k + 1]) if k + 1 < len(s) else float(np.nextafter(s[k], np.inf))


def _spread(frames: list, limit: int) -> list:
    if len(frames) <= limit:
        return frames
    return [frames[i] for i in np.linspace(0, len(frames) - 1, limit).round().astype(int)]


def _best_radius(candidates, cost: float) -> float:
    """The radius of RADIUS_GRID maximising (F0 - F(r)) - cost (T0 - T(r)); candidates(r) -> (T, F)."""
    base_true, base_false = candidates(0.0)
    best, best_gain = 0.0, 0.0
    for radius in RADIUS_GRID[1:]:
        true, false = candidates(radius)
        gain = (base_false - false) - cost * (base_true - true)
        if gain > best_gain:
            best, best_gain = radius, gain
    return best


def _with(stage: InputStage, name: str, **changes) -> InputStage:
    classes = dict(stage.classes)
    classes[name] = ClassInputStage(**{**asdict(classes[name]), **changes})
    return InputStage(classes)


def _total(pairs) -> tuple[int, int]:
    true = false = 0
    for t, f in pairs:
        true, false = true + t, false + f
    return true, false


def _cross_kept(cf: _ClassFrame, kept: np.ndarray, others: tuple[np.ndarray, np.ndarray], radius: float) -> np.ndarray:
    return kept & ~beaten_across_classes(cf.xy, cf.score, others[0], others[1], radius)


def estimate_input_stage(frames: Iterable[Frame], true_detection_cost: float = 50.0, cross_class: bool = True,
                         max_frames: int = MAX_ESTIMATION_FRAMES) -> InputStage:
    """Per-class settings from labelled frames (raw detections with ground truth; see the module docstring)."""
    if not true_detection_cost > 0.0:
        raise ConfigError(f"input_stage.true_detection_cost must be positive, got {true_detection_cost!r}")
    cost = float(true_detection_cost)
    frames = _spread([f for f in frames if f.ground_truth or any(len(d) for d in f.detections.values())],
                     max_frames)
    stage = InputStage.off()
    for name in TRACKING_CLASSES:
        scores = [f.detections[name].score.numpy() for f in frames]
        labels = [_labelled(f.detections[name], f, name) for f in frames]
        most = max((sum(1 for b in f.ground_truth if b.tracking_name == name) for f in frames), default=0)
        threshold = _best_threshold(np.concatenate(scores) if scores else np.zeros(0),
                                    np.concatenate(labels) if labels else np.zeros(0, bool), cost)
        stage = _with(stage, name, score_threshold=threshold, max_boxes=max(20, 2 * most))
    class_frames = {name: [_ClassFrame.of(f.detections[name], f, name, stage.classes[name].score_threshold)
                           for f in frames] for name in TRACKING_CLASSES}
    for name, cfs in class_frames.items():
        radius = _best_radius(lambda r: _total(cf.counts(cf.nms(r)) for cf in cfs), cost)
        stage = _with(stage, name, nms_radius=radius)
    if cross_class:
        kept = {name: [cf.nms(stage.classes[name].nms_radius) for cf in cfs] for name, cfs in class_frames.items()}
        for name, cfs in class_frames.items():
            others = [(np.concatenate([class_frames[o][k].xy[kept[o][k]] for o in class_frames if o != name]),
                       np.concatenate([class_frames[o][k].score[kept[o][k]] for o in class_frames if o != name]))
                      for k in range(len(frames))]
            radius = _best_radius(lambda r: _total(cf.counts(_cross_kept(cf, kept[name][k], others[k], r))
                                                   for k, cf in enumerate(cfs)), cost)
            stage = _with(stage, name, cross_nms_radius=radius)
    for name, s in stage.classes.items():
        log.info("input stage of %s: %s", name, asdict(s))
    return stage
