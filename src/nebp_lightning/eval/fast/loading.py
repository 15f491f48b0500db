"""Ground truth and predictions of a split as the devkit reads them (nuscenes-devkit 1.2.0), scene by scene.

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
  box, appended after the frame's own boxes in order of first appearance of the id.

The submission is read with a lean check (``load_submission`` reporting the field when it fails).
"""

from __future__ import annotations

import json
from bisect import bisect
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nebp_lightning.eval.protocol import DevkitEvaluationError

BIKE_RACK = "static_object.bicycle_rack"

# A box: (tracking id, class, x, y, score); ground-truth boxes have score -1.
Box = tuple


@dataclass
class Scene:
    timestamps: list[int]
    gt: list[list[Box]]
    pred: list[list[Box]]


def split_sample_tokens(nusc, dataroot: Path, version: str, split: str) -> tuple[list[str], bool]:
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
    tokens, is_custom = split_sample_tokens(nusc, dataroot, version, split)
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
