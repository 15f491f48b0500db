"""The devkit's tracking metrics (``TrackingEval``, config ``tracking_nips_2019``), computed fast.

``evaluate_fast`` reads the same submission and data root as ``devkit.evaluate_tracking`` and writes the
same ``metrics_summary.json`` and ``metrics_details.json`` (plus ``"evaluator": "fast"`` in the summary).
It follows nuscenes-devkit 1.2.0 with motmetrics 1.4 rule by rule; what it does differently is only how:

- ground truth: the split's samples in table order; per annotation the tracking class of its category,
  dropped if its centre is not closer to the ego pose (LIDAR_TOP) than the class range (xy distance), if it
  has no lidar and no radar point, or (bicycle, motorcycle) if it lies in a bicycle rack of its sample.
  Predictions: the same range and rack filters. Splits: a name in ``<dataroot>/<version>/splits.json`` is a
  custom split (its samples must all be in the submission, other samples are ignored), as the devkit wrapper
  arranges it for every name of that file; an official name needs the matching version and exactly the
  split's samples;
- scores: every predicted box takes the mean score of its track (tracking id within a scene, all classes,
  boxes kept by the filters), before interpolation;
- interpolation: inside a track's time span, every sample without a box of that id (ground truth and
  predictions alike, ids across classes) gets one, linear in the devkit's weighting (the box nearer in time
  weighs *less*: weight (t_right - t) / (t_right - t_left) on the right box), with the class of the right
  box, appended after the frame's own boxes in order of first appearance of the id;
- matching per class, scene and frame (frames with neither ground truth nor prediction do not count):
  centre distances in xy, pairs at 2 m or more are not allowed; an object keeps the hypothesis it was last
  matched to (in this scene) while that is present and within 2 m; the rest is a maximum-cardinality,
  minimum-distance assignment solved by the same LAP routine motmetrics uses; a match to another hypothesis
  than the object's last one is an identity switch; unmatched objects are misses, unmatched hypotheses
  false positives;
- thresholds: the scores of the MATCH events (switches excluded) of an unthresholded pass give 40 score
  thresholds for recalls 0.1 .. 1 (np.interp; unreached recalls NaN); every distinct threshold gets a full
  pass keeping boxes with score >= threshold; then MOTA/MOTAR/MOTP/FAF/MT/ML/FRAG/TID/LGD as motmetrics and
  the devkit define them, AMOTA/AMOTP as the means over the 40 recalls with NaN replaced by the worst value,
  the MOT metrics at the threshold of the best MOTA (first one), classes absent from the ground truth NaN.

Speed: ground truth and predictions are read once (from an already opened ``NuScenes`` when given; the
submission with a lean check, ``load_submission`` reporting the field when it fails); a class frame's
distances are computed once per distinct set of kept boxes (a threshold keeps every box with a score above
it, so the number kept identifies the set); a scene whose kept boxes equal those of an earlier threshold
reuses its events, and one that keeps the same boxes in its first frames resumes from that run's state (the
accumulator starts afresh in each scene and depends only on the frames so far); frames without ground
truth or without kept boxes need no matching, a frame whose remaining allowed pairs are disjoint needs no
assignment solver; the per-object metrics are vectorised; ``workers`` spreads the classes over forked
processes (on a machine whose cores are busy it gains nothing).

Exactness: every decision (filters, score means, interpolation, thresholds, which pairs match, switches)
uses the same floating-point operations on the same values as the devkit, including scikit-learn's distance
formula ``sqrt(|x|^2 - 2 x.y + |y|^2)`` evaluated on the same matrices (the kept boxes of a frame: the BLAS
product behind it can round differently for another matrix shape, so distances are not sliced from a
larger matrix) and motmetrics' own LAP routine for the assignments that need one (ties resolve alike). So
every count (TP, FP, FN, IDS, FRAG, MT, ML, GT, frames) and every metric computed from counts is
identical, and so are TID / LGD (sums of multiples of 0.5). Not bit-identical: the total matched distance
behind MOTP (and AMOTP), which the devkit adds over its scenes in the iteration order of a set of scene
tokens (string hashing, so it changes from process to process: two devkit runs differ as well) and we add
scene by scene: rounding only, at most 2e-16 absolute on the test and benchmark sets, against the 1e-6 the
tests demand. ``eval_time`` is each evaluator's own run time.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from bisect import bisect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nebp_lightning.atomic import write_atomic
from nebp_lightning.errors import MissingFileError
from nebp_lightning.eval.devkit import CONFIG_NAME, DevkitEvaluationError

BIKE_RACK = "static_object.bicycle_rack"


# --- numeric primitives (shared with the devkit speed-ups) ---------------------------------------------------
def center_distances(gt_xy: np.ndarray, pred_xy: np.ndarray) -> np.ndarray:
    """scikit-learn's ``euclidean_distances`` for float64 arrays without its input checks: the same operations
    in the same order (-2 X Y^T, + |x|^2, + |y|^2, clip at 0, sqrt), hence the same bits."""
    distances = -2 * (gt_xy @ pred_xy.T)
    distances += np.einsum("ij,ij->i", gt_xy, gt_xy)[:, None]
    distances += np.einsum("ij,ij->i", pred_xy, pred_xy)[None, :]
    np.maximum(distances, 0, out=distances)
    return np.sqrt(distances, out=distances)


@dataclass(frozen=True)
class ObjectMetrics:
    mostly_tracked: int
    mostly_lost: int
    fragmentations: int
    tid: float  # track initialisation duration (s), NaN without any tracked object
    lgd: float  # longest gap duration (s), NaN without any tracked object


def object_metrics(obj: np.ndarray, frame: np.ndarray, miss: np.ndarray) -> ObjectMetrics:
    """MT, ML (motmetrics), FRAG, TID, LGD (devkit) from the object events (MATCH, SWITCH, MISS) in event order.

    obj: object code per event; frame: frame number (increasing in event order within an object); miss: MISS.
    An object's ratio tracked/present >= 0.8 is mostly tracked, < 0.2 mostly lost; a fragmentation is a MISS
    right after a non-MISS before the object's last non-MISS; TID is the frames from an object's first event
    to its first non-MISS, LGD its longest run of frames without a non-MISS between its first and last event,
    both times 0.5 s and averaged over the objects with a non-MISS.
    """
    if len(obj) == 0:
        return ObjectMetrics(0, 0, 0, math.nan, math.nan)
    order = np.argsort(obj, kind="stable")
    obj, frame, miss = obj[order], frame[order], miss[order]
    starts = np.flatnonzero(np.r_[True, obj[1:] != obj[:-1]])
    ends = np.r_[starts[1:], len(obj)]  # exclusive
    counts = ends - starts
    hit = ~miss
    tracked = np.add.reduceat(hit.astype(np.int64), starts)
    ratio = tracked / counts
    mostly_tracked = int(np.count_nonzero(ratio >= 0.8))
    mostly_lost = int(np.count_nonzero(ratio < 0.2))

    group = np.repeat(np.arange(len(starts)), counts)
    position = np.arange(len(obj))
    big = len(obj) + 1
    first_hit = np.minimum.reduceat(np.where(hit, position, big), starts)
    last_hit = np.maximum.reduceat(np.where(hit, position, -1), starts)
    follows_hit = np.r_[False, hit[:-1]] & np.r_[False, obj[1:] == obj[:-1]]
    fragmentations = int(np.count_nonzero(miss & follows_hit & (position < last_hit[group])))

    seen = tracked > 0
    matched = int(np.count_nonzero(seen))
    if matched == 0:
        return ObjectMetrics(mostly_tracked, mostly_lost, fragmentations, math.nan, math.nan)
    first_frame, last_frame = frame[starts], frame[ends - 1]
    tid_frames = frame[np.minimum(first_hit, len(obj) - 1)] - first_frame
    # Gaps between consecutive hit frames of an object, before its first hit and after its last hit.
    hit_pos = np.flatnonzero(hit)
    hit_group = group[hit_pos]
    inner = np.zeros(len(starts), dtype=np.int64)
    if len(hit_pos) > 1:
        same = hit_group[1:] == hit_group[:-1]
        gaps = frame[hit_pos[1:]] - frame[hit_pos[:-1]] - 1
        np.maximum.at(inner, hit_group[1:][same], gaps[same])
    lead = frame[np.minimum(first_hit, len(obj) - 1)] - first_frame
    trail = last_frame - frame[np.maximum(last_hit, 0)]
    longest = np.maximum(np.maximum(inner, lead), trail)
    tid = float(np.sum(tid_frames[seen] * 0.5)) / matched
    lgd = float(np.sum(longest[seen] * 0.5)) / matched
    return ObjectMetrics(mostly_tracked, mostly_lost, fragmentations, tid, lgd)


# --- reading ground truth and predictions ----------------------------------------------------------------------
# A box: (tracking id, class, x, y, score); ground-truth boxes have score -1.
Box = tuple


@dataclass
class Scene:
    timestamps: list[int]
    gt: list[list[Box]]
    pred: list[list[Box]]


def _config():
    from nuscenes.eval.common.config import config_factory

    return config_factory(CONFIG_NAME)


def _split_sample_tokens(nusc, dataroot: Path, version: str, split: str) -> tuple[list[str], bool]:
    """The split's sample tokens in sample-table order and whether the split is a custom one (splits.json)."""
    from nuscenes.utils.splits import create_splits_scenes, is_predefined_split

    custom_file = dataroot / version / "splits.json"
    custom = {}
    if custom_file.is_file():
        custom = json.loads(custom_file.read_text())
    if isinstance(custom, dict) and split in custom:
        names, is_custom = custom[split], True
        if not isinstance(names, list):
            raise DevkitEvaluationError(f"{custom_file}: split {split!r} must be a list of scene names")
    elif is_predefined_split(split):
        needs = {"train": "trainval", "val": "trainval", "train_detect": "trainval", "train_track": "trainval",
                 "mini_train": "mini", "mini_val": "mini", "test": "test"}[split]
        if not version.endswith(needs):
            raise DevkitEvaluationError(f"split {split!r} needs a nuScenes version ending in {needs!r}, got {version!r}")
        names, is_custom = create_splits_scenes()[split], False
    else:
        raise DevkitEvaluationError(f"split {split!r} is neither an official nuScenes split nor in {custom_file}")
    names = set(names)
    scene_name = {scene["token"]: scene["name"] for scene in nusc.scene}
    tokens = [sample["token"] for sample in nusc.sample if scene_name[sample["scene_token"]] in names]
    if not tokens:
        raise DevkitEvaluationError(f"split {split!r} of {dataroot / version} has no sample")
    return tokens, is_custom


def _ego_xyz(nusc, sample: dict, where: Path) -> list[float]:
    lidar = sample["data"].get("LIDAR_TOP")
    if lidar is None:
        raise DevkitEvaluationError(f"{where / 'sample_data.json'}: sample {sample['token']!r} has no LIDAR_TOP "
                                  "key frame (needed for the ego pose)")
    return nusc.get("ego_pose", nusc.get("sample_data", lidar)["ego_pose_token"])["translation"]


def _in_range(translations: np.ndarray, names: list[str], ego: list[float], class_range: dict) -> np.ndarray:
    """The devkit's distance filter: xy distance to the ego pose strictly below the class range."""
    if len(names) == 0:
        return np.zeros(0, dtype=bool)
    dx = translations[:, 0] - ego[0]
    dy = translations[:, 1] - ego[1]
    dist = np.sqrt(dx ** 2 + dy ** 2)
    return dist < np.array([class_range[name] for name in names], dtype=float)


def _rack_filter(nusc, sample: dict, boxes: list[Box], translations: list) -> list[Box]:
    """Drop bicycles and motorcycles whose centre lies inside a bicycle rack annotation of the sample."""
    racks = [a for a in (nusc.get("sample_annotation", t) for t in sample["anns"]) if a["category_name"] == BIKE_RACK]
    if not racks:
        return boxes
    from nuscenes.utils.data_classes import Box as DevkitBox
    from nuscenes.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion

    rack_boxes = [DevkitBox(r["translation"], r["size"], Quaternion(r["rotation"])) for r in racks]
    kept = []
    for box, translation in zip(boxes, translations):
        if box[1] in ("bicycle", "motorcycle"):
            point = np.expand_dims(np.array(translation), axis=1)
            if any(np.sum(points_in_box(rack, point)) > 0 for rack in rack_boxes):
                continue
        kept.append(box)
    return kept


_VECTORS = (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2))


def _read_results(result_path: Path) -> tuple[dict[str, list[dict]], dict]:
    """(results, meta) of a submission file, every box checked as ``submission.load_submission`` checks it.

    A lean pass over the JSON (the per-box dataclasses of load_submission cost seconds on large splits); on
    any failure load_submission itself reads the file, so the error names the file and field the same way."""
    from nebp_lightning.data.classes import TRACKING_CLASSES
    from nebp_lightning.eval.submission import load_submission

    names = set(TRACKING_CLASSES)
    try:
        with result_path.open() as file:
            content = json.load(file)
        results, meta = content["results"], content["meta"]
        ok = isinstance(results, dict) and isinstance(meta, dict)
        boxes = [box for token, token_boxes in results.items() for box in token_boxes] if ok else []
        for token, token_boxes in results.items() if ok else ():
            for box in token_boxes:
                score = float(box["tracking_score"])
                ok = (box["sample_token"] == token and box["tracking_name"] in names and 0.0 <= score <= 1.0
                      and isinstance(box["tracking_id"], str) and box["tracking_id"] != "")
                if not ok:
                    break
            if not ok:
                break
        for key, n in _VECTORS if ok and boxes else ():
            values = np.array([box[key] for box in boxes], dtype=float)  # ragged lists raise ValueError
            ok = ok and values.shape == (len(boxes), n) and bool(np.isfinite(values).all())
    except (ValueError, KeyError, TypeError, AttributeError):
        ok = False
    if not ok:
        load_submission(result_path)  # raises the precise SubmissionError
        raise DevkitEvaluationError(f"{result_path}: not a valid tracking submission")
    return results, meta


def _load_results(result_path: Path, tokens: list[str], is_custom: bool, max_boxes: int) -> tuple[dict, dict]:
    """(results restricted to the split's tokens, meta), checked as the devkit and our reader check them."""
    results, meta = _read_results(result_path)
    if is_custom:
        missing = [t for t in tokens if t not in results]
        if missing:
            raise DevkitEvaluationError(f"{result_path}: results lack sample token {missing[0]!r} of the split "
                                        f"({len(missing)} missing)")
        results = {t: results[t] for t in tokens}
    elif set(results) != set(tokens):
        extra = sorted(set(results) - set(tokens))[:1]
        lacking = sorted(set(tokens) - set(results))[:1]
        raise DevkitEvaluationError(f"{result_path}: the samples of the submission do not match the split's "
                                    f"(extra: {extra}, missing: {lacking})")
    for token, boxes in results.items():
        if len(boxes) > max_boxes:
            raise DevkitEvaluationError(f"{result_path}: results[{token!r}] has {len(boxes)} boxes, at most "
                                        f"{max_boxes} are allowed")
    return results, meta


def load_scenes(nusc, dataroot: Path, version: str, split: str, result_path: Path, cfg) -> tuple[list[Scene], dict]:
    """Filtered ground truth and predictions of every scene of the split (boxes in devkit order), and the meta."""
    tokens, is_custom = _split_sample_tokens(nusc, dataroot, version, split)
    results, meta = _load_results(result_path, tokens, is_custom, int(cfg.max_boxes_per_sample))
    where = dataroot / version
    class_range = cfg.class_range
    from nebp_lightning.data.classes import tracking_class_of_category

    by_sample: dict[str, tuple[list[Box], list[Box]]] = {}
    any_gt = False
    for token in tokens:
        sample = nusc.get("sample", token)
        ego = _ego_xyz(nusc, sample, where)
        gt, gt_xyz = [], []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = tracking_class_of_category(ann["category_name"])
            if name is None:
                continue
            any_gt = True
            if ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue
            gt.append((ann["instance_token"], name, ann["translation"][0], ann["translation"][1], -1.0))
            gt_xyz.append(ann["translation"])
        keep = _in_range(np.array(gt_xyz, dtype=float).reshape(-1, 3), [b[1] for b in gt], ego, class_range)
        gt = _rack_filter(nusc, sample, [b for b, k in zip(gt, keep) if k], [x for x, k in zip(gt_xyz, keep) if k])
        pred = [(b["tracking_id"], b["tracking_name"], float(b["translation"][0]), float(b["translation"][1]),
                 float(b["tracking_score"])) for b in results[token]]
        pred_xyz = [b["translation"] for b in results[token]]
        keep = _in_range(np.array(pred_xyz, dtype=float).reshape(-1, 3), [b[1] for b in pred], ego, class_range)
        pred = _rack_filter(nusc, sample, [b for b, k in zip(pred, keep) if k],
                            [x for x, k in zip(pred_xyz, keep) if k])
        by_sample[token] = (gt, pred)
    if not any_gt:
        raise DevkitEvaluationError(f"split {split!r} of {where}: no ground-truth box of a tracking class; "
                                  "metrics are undefined")

    scenes = []
    for scene_token in dict.fromkeys(nusc.get("sample", t)["scene_token"] for t in tokens):
        scene = nusc.get("scene", scene_token)
        timestamps, gt, pred = [], [], []
        token = scene["first_sample_token"]
        while True:
            sample = nusc.get("sample", token)
            boxes = by_sample.get(token, ([], []))
            timestamps.append(sample["timestamp"])
            gt.append(list(boxes[0]))
            pred.append(list(boxes[1]))
            if token == scene["last_sample_token"]:
                break
            token = sample["next"]
        pred = _track_mean_scores(pred)
        scenes.append(Scene(timestamps, _interpolate(timestamps, gt), _interpolate(timestamps, pred)))
    return scenes, meta


def _track_mean_scores(frames: list[list[Box]]) -> list[list[Box]]:
    """Every box's score replaced by the mean (np.mean, chronological order) of its track's scores."""
    scores: dict[str, list[float]] = {}
    for boxes in frames:
        for box in boxes:
            scores.setdefault(box[0], []).append(box[4])
    mean = {track: float(np.mean(values)) for track, values in scores.items()}
    return [[(b[0], b[1], b[2], b[3], mean[b[0]]) for b in boxes] for boxes in frames]


def _interpolate(timestamps: list[int], frames: list[list[Box]]) -> list[list[Box]]:
    """Fill the samples inside each id's time span that lack a box of that id (devkit weighting and order)."""
    track_times: dict[str, list[int]] = {}
    track_boxes: dict[str, list[Box]] = {}
    track_frames: dict[str, set[int]] = {}
    for k, (ts, boxes) in enumerate(zip(timestamps, frames)):
        for box in boxes:
            track_times.setdefault(box[0], []).append(ts)
            track_boxes.setdefault(box[0], []).append(box)
            track_frames.setdefault(box[0], set()).add(k)
    added: list[list[Box]] = [[] for _ in frames]
    index = {ts: k for k, ts in enumerate(timestamps)}
    for track, times in track_times.items():
        present = track_frames[track]
        for k in range(index[times[0]], index[times[-1]] + 1):
            if k in present:
                continue
            ts = timestamps[k]
            right = bisect(times, ts)
            left_ts, right_ts = times[right - 1], times[right]
            left_box, right_box = track_boxes[track][right - 1], track_boxes[track][right]
            ratio = float(right_ts - ts) / (right_ts - left_ts)
            added[k].append((track, right_box[1],
                             (1.0 - ratio) * float(left_box[2]) + ratio * float(right_box[2]),
                             (1.0 - ratio) * float(left_box[3]) + ratio * float(right_box[3]),
                             (1.0 - ratio) * float(left_box[4]) + ratio * float(right_box[4])))
    return [boxes + extra for boxes, extra in zip(frames, added)]


# --- per-class accumulation ------------------------------------------------------------------------------------
@dataclass
class FrameView:
    """A class frame's boxes with score >= a threshold, as the matching needs them."""

    hyp: list[int]
    score: list[float]
    pairs: dict[tuple[int, int], float]  # allowed (object, hypothesis) index pairs and their distance
    dist: np.ndarray  # [objects, hypotheses], NaN where a pair may not match


@dataclass
class ClassFrame:
    """The ground truth and predictions of one class in one frame of a scene."""

    gt: list[int]  # object codes
    hyp: np.ndarray  # hypothesis codes
    score: np.ndarray
    gt_xy: np.ndarray
    pred_xy: np.ndarray
    match_distance: float
    views: dict[int, FrameView] = field(default_factory=dict)  # by number of boxes kept

    def view(self, threshold: float | None, kept: int) -> FrameView:
        """The boxes with score >= threshold (all for None), ``kept`` of them. Kept per number of boxes kept:
        the same number means the same boxes, so a frame's distances are computed once per distinct subset.
        They are computed on the subset, not sliced from the full matrix, as the devkit does: the BLAS product
        behind the formula may round differently for another matrix shape."""
        view = self.views.get(kept)
        if view is None:
            hyp, score, pred_xy = self.hyp, self.score, self.pred_xy
            if kept < len(self.score):
                keep = self.score >= threshold
                hyp, score, pred_xy = hyp[keep], score[keep], pred_xy[keep]
            dist = _allowed_distances(self.gt_xy, pred_xy, self.match_distance)
            rows, cols = np.nonzero(~np.isnan(dist))
            pairs = dict(zip(zip(rows.tolist(), cols.tolist()), dist[rows, cols].tolist()))
            view = self.views[kept] = FrameView(hyp.tolist(), score.tolist(), pairs, dist)
        return view


@dataclass
class SceneEvents:
    """The MOT events of one scene at one threshold, reduced to what the metrics need."""

    frames: int = 0
    matches: int = 0
    switches: int = 0
    false_positives: int = 0
    misses: int = 0
    distances: list[float] = field(default_factory=list)  # of MATCH and SWITCH events
    obj: list[int] = field(default_factory=list)  # object events (MATCH, SWITCH, MISS)
    frame: list[int] = field(default_factory=list)
    miss: list[bool] = field(default_factory=list)
    match_scores: list[float] = field(default_factory=list)  # scores of the boxes of MATCHed hypotheses


def class_frames(scene: Scene, class_name: str, match_distance: float) -> list[ClassFrame]:
    """The frames of one class of one scene. Ids are coded per scene, as motmetrics' merge of the scenes'
    accumulators keeps them apart."""
    frames = []
    codes: dict[str, int] = {}
    hyp_codes: dict[str, int] = {}
    for gt_boxes, pred_boxes in zip(scene.gt, scene.pred):
        gt = [b for b in gt_boxes if b[1] == class_name]
        pred = [b for b in pred_boxes if b[1] == class_name]
        frames.append(ClassFrame(
            gt=[codes.setdefault(b[0], len(codes)) for b in gt],
            hyp=np.array([hyp_codes.setdefault(b[0], len(hyp_codes)) for b in pred], dtype=np.int64),
            score=np.array([b[4] for b in pred], dtype=float),
            gt_xy=np.array([b[2:4] for b in gt], dtype=float).reshape(-1, 2),
            pred_xy=np.array([b[2:4] for b in pred], dtype=float).reshape(-1, 2),
            match_distance=match_distance))
    return frames


def _allowed_distances(gt_xy: np.ndarray, pred_xy: np.ndarray, match_distance: float) -> np.ndarray:
    """The devkit's distance matrix of a frame: NaN where a pair may not match (empty if either side is)."""
    if len(gt_xy) == 0 or len(pred_xy) == 0:
        return np.empty((len(gt_xy), len(pred_xy)))
    dist = center_distances(gt_xy, pred_xy)
    dist[dist >= match_distance] = np.nan
    return dist


def _assign(view: FrameView, gt_free: list[bool], hyp_free: list[bool]) -> list[tuple[int, int]]:
    """motmetrics' second step: the remaining objects and hypotheses, maximum cardinality, then minimum distance."""
    free = [(i, j) for (i, j) in view.pairs if gt_free[i] and hyp_free[j]]
    if len({i for i, _ in free}) == len(free) == len({j for _, j in free}):
        return free  # disjoint pairs: every maximum-cardinality assignment takes all of them, no solver needed
    from motmetrics.lap import linear_sum_assignment

    masked = view.dist.copy()
    masked[~np.array(gt_free), :] = np.nan
    masked[:, ~np.array(hyp_free)] = np.nan
    rows, cols = linear_sum_assignment(masked)  # the solver motmetrics picks, on the matrix it would see
    return [(i, j) for i, j in zip(rows.tolist(), cols.tolist()) if not math.isnan(masked[i, j])]


@dataclass
class FrameEvents:
    """The MOT events of one frame (counted: the frame had ground truth or predictions)."""

    counted: bool = False
    matches: int = 0
    switches: int = 0
    false_positives: int = 0
    misses: int = 0
    distances: list[float] = field(default_factory=list)
    obj: list[int] = field(default_factory=list)
    miss: list[bool] = field(default_factory=list)
    assigned: list[tuple[int, int]] = field(default_factory=list)  # (object, hypothesis) matched in this frame
    match_scores: list[float] = field(default_factory=list)
    pairs: list[tuple[int, int, bool]] = field(default_factory=list)  # (object index, hypothesis index, switch)


def frame_events(fr: ClassFrame, view: FrameView, last: dict[int, int], scores: bool) -> FrameEvents:
    """motmetrics' MOTAccumulator.update for one frame; last (object -> hypothesis it was last matched to in
    this scene) is updated. scores: collect the scores of the boxes of MATCHed hypotheses."""
    gt, hyp = fr.gt, view.hyp
    n, k = len(gt), len(hyp)
    out = FrameEvents()
    if n == 0 and k == 0:
        return out
    out.counted = True
    gt_free, hyp_free = [True] * n, [True] * k
    pairs: list[tuple[int, int, bool]] = []  # (object index, hypothesis index, switch)
    if view.pairs:
        positions: dict[int, list[int]] = {}
        for j, h in enumerate(hyp):
            positions.setdefault(h, []).append(j)
        # 1. An object keeps the hypothesis it was last matched to, if present (first free box of that id)
        # and within the match distance.
        for i, o in enumerate(gt):
            same = positions.get(last.get(o, -1))
            if same is None:
                continue
            j = same[0] if hyp_free[same[0]] else next((j for j in same if hyp_free[j]), None)
            if j is None or (i, j) not in view.pairs:
                continue
            gt_free[i] = hyp_free[j] = False
            pairs.append((i, j, False))
        # 2. The rest by assignment; a match to another hypothesis than the last one is a switch.
        for i, j in _assign(view, gt_free, hyp_free):
            o, h = gt[i], hyp[j]
            pairs.append((i, j, o in last and last[o] != h))
            gt_free[i] = hyp_free[j] = False
    matched_hyps = set()
    for i, j, switch in pairs:
        o, h = gt[i], hyp[j]
        last[o] = h
        out.assigned.append((o, h))
        out.distances.append(view.pairs[i, j])
        out.obj.append(o)
        out.miss.append(False)
        if switch:
            out.switches += 1
        else:
            out.matches += 1
            matched_hyps.add(h)
    for i in range(n):
        if gt_free[i]:
            out.misses += 1
            out.obj.append(gt[i])
            out.miss.append(True)
    out.false_positives = hyp_free.count(True)
    out.pairs = pairs  # which boxes matched, for a drawing of the frame (eval/scene_plot.py)
    if scores and matched_hyps:
        out.match_scores = [score for h, score in zip(hyp, view.score) if h in matched_hyps]
    return out


class SceneRuns:
    """The accumulations of one class in one scene at every threshold evaluated so far.

    The accumulator starts afresh in each scene and its state after a frame depends only on the boxes kept
    so far; a threshold that keeps the same boxes in the first frames as an earlier run (same number kept
    per frame = same boxes) takes that run's events of those frames and its state after them, and matches
    only the frames from the first one that differs.
    """

    def __init__(self, frames: list[ClassFrame]):
        self.frames = frames
        self.runs: list[tuple[list[int], list[FrameEvents]]] = []

    def events(self, threshold: float | None, kept: list[int]) -> SceneEvents:
        prefix, source = 0, None
        for run_kept, records in self.runs:
            common = next((f for f, (a, b) in enumerate(zip(run_kept, kept)) if a != b), len(kept))
            if common > prefix:
                prefix, source = common, records
        records = list(source[:prefix]) if source else []
        last: dict[int, int] = {}
        for record in records:
            last.update(record.assigned)
        for f in range(prefix, len(self.frames)):
            fr = self.frames[f]
            if fr.gt and kept[f]:
                records.append(frame_events(fr, fr.view(threshold, kept[f]), last, scores=threshold is None))
            else:  # nothing to match: misses or false positives only, the accumulator's memory unchanged
                records.append(FrameEvents(counted=bool(fr.gt) or kept[f] > 0, false_positives=kept[f],
                                           misses=len(fr.gt), obj=list(fr.gt), miss=[True] * len(fr.gt)))
        self.runs.append((kept, records))
        return _scene_total(records)


def _scene_total(records: list[FrameEvents]) -> SceneEvents:
    out = SceneEvents()
    for record in records:
        if not record.counted:
            continue
        out.matches += record.matches
        out.switches += record.switches
        out.false_positives += record.false_positives
        out.misses += record.misses
        out.distances.extend(record.distances)
        out.obj.extend(record.obj)
        out.frame.extend([out.frames] * len(record.obj))
        out.miss.extend(record.miss)
        out.match_scores.extend(record.match_scores)
        out.frames += 1
    return out


def threshold_metrics(parts: list[SceneEvents]) -> dict[str, float]:
    """The devkit's per-threshold row (its names) from the events of every scene."""
    frames = sum(p.frames for p in parts)
    tp = sum(p.matches for p in parts)
    ids = sum(p.switches for p in parts)
    fp = sum(p.false_positives for p in parts)
    fn = sum(p.misses for p in parts)
    gt = tp + ids + fn
    detections = tp + ids
    distance = float(np.sum(np.concatenate([np.asarray(p.distances, dtype=float) for p in parts])))
    offsets = np.cumsum([0] + [max(p.obj, default=-1) + 1 for p in parts])  # objects stay distinct per scene
    objects = object_metrics(np.concatenate([np.asarray(p.obj, dtype=np.int64) + off for p, off in zip(parts, offsets)]),
                             np.concatenate([np.asarray(p.frame, dtype=np.int64) for p in parts]),
                             np.concatenate([np.asarray(p.miss, dtype=bool) for p in parts]))
    recall_tp = tp / gt
    nominator = (fn + ids + fp) - (1 - recall_tp) * gt
    denominator = recall_tp * gt
    motar = math.nan if denominator == 0 else max(0.0, 1 - 1.0 * nominator / denominator)
    return {
        "gt": gt, "tp": tp, "fp": fp, "fn": fn, "ids": ids,
        "motar": motar,
        "mota": max(0.0, 1.0 - (fn + ids + fp) / gt),
        "motp": math.nan if detections == 0 else distance / detections,
        "faf": fp / frames * 100,
        "mt": objects.mostly_tracked, "ml": objects.mostly_lost, "frag": objects.fragmentations,
        "recall": detections / gt,
        "tid": objects.tid, "lgd": objects.lgd,
    }


def _thresholds(scores: list[float], gt_box_count: int, cfg) -> tuple[list[float], list[float]]:
    """The devkit's score thresholds (ascending, NaN for unreached recalls first) and their recalls."""
    n = int(cfg.num_thresholds)
    if not scores:
        return [math.nan] * n, [math.nan] * n
    ordered = np.sort(np.array(scores))[::-1]
    recall = np.array(range(1, len(ordered) + 1)) / gt_box_count
    rec_interp = np.linspace(cfg.min_recall, 1, n).round(12)
    thresholds = np.interp(rec_interp, recall, ordered, right=0)
    thresholds[rec_interp > np.max(recall)] = np.nan
    return thresholds.tolist()[::-1], rec_interp.tolist()[::-1]


def evaluate_class(scenes: list[list[ClassFrame]], gt_tracks: int, cfg) -> dict[str, np.ndarray] | None:
    """The devkit's TrackingMetricData arrays of one class (confidence, recall_hypo, every metric), None when
    the class has no ground truth. gt_tracks: the number of distinct ground-truth ids of the class."""
    gt_box_count = sum(len(fr.gt) for frames in scenes for fr in frames)
    if gt_box_count == 0:
        return None
    n = int(cfg.num_thresholds)
    scores = [np.concatenate([fr.score for fr in frames] + [np.zeros(0)]) for frames in scenes]
    ends = [np.cumsum([len(fr.score) for fr in frames], dtype=np.int64) for frames in scenes]  # frame bounds
    cache: list[dict[int, SceneEvents]] = [{} for _ in scenes]
    runs = [SceneRuns(frames) for frames in scenes]

    def events_at(threshold: float | None) -> list[SceneEvents]:
        parts = []
        for s, frames in enumerate(scenes):
            above = np.ones(len(scores[s]), dtype=bool) if threshold is None else scores[s] >= threshold
            kept = int(np.count_nonzero(above))
            if kept not in cache[s]:  # same number kept = same boxes kept (all boxes above a threshold)
                counts = np.r_[0, np.cumsum(above)][np.r_[0, ends[s]]]
                cache[s][kept] = runs[s].events(threshold, np.diff(counts).tolist())
            parts.append(cache[s][kept])
        return parts

    unthresholded = events_at(None)
    thresholds, recalls = _thresholds([x for p in unthresholded for x in p.match_scores], gt_box_count, cfg)
    rows = []
    for t, threshold in enumerate(thresholds):
        if math.isnan(threshold) or threshold in thresholds[:t]:
            continue
        rows.append(threshold_metrics(events_at(threshold)))

    md = {"confidence": np.array(thresholds, dtype=float), "recall_hypo": np.array(recalls, dtype=float)}
    valid = [t for t in thresholds if not math.isnan(t)]
    unachieved = n - len(valid)
    repeats = [int(np.sum(np.array(thresholds) == t)) for t in np.unique(valid)]
    for name in _ROW_METRICS:
        if not rows:
            worst = cfg.metric_worst[name]
            if worst == -1:
                worst = {"ml": gt_tracks, "gt": gt_box_count, "fn": gt_box_count}.get(name, math.nan)
            md[name] = np.array([worst] * n, dtype=float)
        else:
            values = [row[name] for row, r in zip(rows, repeats) for _ in range(r)]
            md[name] = np.array([math.nan] * unachieved + values, dtype=float)
    return md


_ROW_METRICS = ("gt", "tp", "fp", "fn", "ids", "motar", "mota", "motp", "faf", "mt", "ml", "frag", "recall", "tid",
                "lgd")


def _class_metric_data(scenes: list[Scene], class_name: str, cfg) -> dict[str, np.ndarray] | None:
    frames = [class_frames(scene, class_name, float(cfg.dist_th_tp)) for scene in scenes]
    gt_tracks = len({b[0] for scene in scenes for boxes in scene.gt for b in boxes if b[1] == class_name})
    return evaluate_class(frames, gt_tracks, cfg)


_FORKED: tuple | None = None  # (scenes, cfg) inherited by forked workers


def _forked_class(class_name: str) -> dict[str, np.ndarray] | None:
    scenes, cfg = _FORKED
    return _class_metric_data(scenes, class_name, cfg)


def _evaluate_classes(scenes: list[Scene], cfg, workers: int) -> dict[str, dict[str, np.ndarray] | None]:
    """Every class's metric data; with workers > 1 the classes are spread over forked processes (largest
    first), which inherit the loaded scenes instead of receiving them."""
    global _FORKED
    names = list(cfg.class_names)
    if workers <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return {name: _class_metric_data(scenes, name, cfg) for name in names}
    size = {name: 0 for name in names}
    for scene in scenes:
        for boxes in scene.pred:
            for box in boxes:
                size[box[1]] += 1
    order = sorted(names, key=lambda name: -size[name])
    _FORKED = (scenes, cfg)
    try:
        with multiprocessing.get_context("fork").Pool(min(workers, len(names))) as pool:
            results = pool.map(_forked_class, order, chunksize=1)
    finally:
        _FORKED = None
    return dict(zip(order, results))


# --- summary ----------------------------------------------------------------------------------------------------
def summarize_classes(per_class: dict[str, dict[str, np.ndarray] | None], cfg, eval_time: float, meta: dict
                      ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(metrics_summary.json content, metrics_details.json content) in the devkit's structure."""
    from nuscenes.eval.tracking.constants import AVG_METRIC_MAP
    from nuscenes.eval.tracking.data_classes import TrackingMetricData, TrackingMetricDataList, TrackingMetrics

    metrics = TrackingMetrics(cfg)
    details = TrackingMetricDataList()
    for class_name in cfg.class_names:
        md = TrackingMetricData()
        arrays = per_class.get(class_name)
        for name, values in (arrays or {}).items():
            md.set_metric(name, values)
        details.set(class_name, md)
        if not np.all(np.isnan(md.mota)):
            best = int(np.nanargmax(md.mota))
            for name in _ROW_METRICS:
                metrics.add_label_metric(name, class_name, md.get_metric(name)[best])
        for avg_name, name in AVG_METRIC_MAP.items():
            values = np.array(md.get_metric(name), dtype=float)
            if np.all(np.isnan(values)):
                value = math.nan
            else:
                values[np.isnan(values)] = cfg.metric_worst[avg_name]
                value = float(np.nanmean(values))
            metrics.add_label_metric(avg_name, class_name, value)
    metrics.add_runtime(eval_time)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of a metric NaN for every class
        summary = metrics.serialize()
    summary["meta"] = dict(meta)
    return summary, details.serialize()


def evaluate_fast(result_path: str | os.PathLike, dataroot: str | os.PathLike, version: str, split: str,
                  output_dir: str | os.PathLike, nusc=None, verbose: bool = False, workers: int = 1
                  ) -> dict[str, Any]:
    """The devkit's tracking evaluation of a submission, fast; writes ``output_dir/metrics_summary.json``
    (with ``"evaluator": "fast"``) and ``metrics_details.json`` and returns the summary.

    nusc: an already opened ``NuScenes(version, dataroot)`` to reuse (its tables are not loaded again).
    workers: processes to spread the classes over (forked; 1: all in this process).
    """
    result_path, dataroot, output_dir = Path(result_path), Path(dataroot), Path(output_dir)
    if not result_path.is_file():
        raise MissingFileError(f"tracking submission {result_path} does not exist")
    if not (dataroot / version).is_dir():
        raise MissingFileError(f"nuScenes tables {dataroot / version} (dataroot/version) do not exist")
    if nusc is None:
        from nuscenes import NuScenes

        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=verbose)
    elif nusc.version != version or Path(nusc.dataroot).resolve() != dataroot.resolve():
        raise ValueError(f"evaluate_fast: nusc holds {Path(nusc.dataroot) / nusc.version}, not {dataroot / version}")
    start = time.time()
    cfg = _config()
    scenes, meta = load_scenes(nusc, dataroot, version, split, result_path, cfg)
    per_class = _evaluate_classes(scenes, cfg, workers)
    summary, details = summarize_classes(per_class, cfg, time.time() - start, meta)
    summary["evaluator"] = "fast"
    write_atomic(output_dir / "metrics_summary.json", json.dumps(summary, indent=2))
    write_atomic(output_dir / "metrics_details.json", json.dumps(details, indent=2))
    if verbose:
        print(f"fast evaluation of {result_path}: AMOTA {summary['amota']:.4f} in {summary['eval_time']:.1f} s")
    return summary
