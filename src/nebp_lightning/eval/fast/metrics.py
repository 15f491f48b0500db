"""The devkit's tracking metrics of one class from its matched events, and the summary of all classes.

Thresholds: the scores of the MATCH events (switches excluded) of an unthresholded pass give 40 score thresholds
for recalls 0.1 .. 1 (np.interp; unreached recalls NaN); every distinct threshold gets a full pass keeping boxes
with score >= threshold; then MOTA/MOTAR/MOTP/FAF/MT/ML/FRAG/TID/LGD as motmetrics and the devkit define them,
AMOTA/AMOTP as the means over the 40 recalls with NaN replaced by the worst value, the MOT metrics at the
threshold of the best MOTA (first one), classes absent from the ground truth NaN. A scene whose kept boxes
equal those of an earlier threshold reuses its events; the per-object metrics are vectorised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from nebp_lightning.eval.fast.matching import ClassFrame, SceneEvents, SceneRuns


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
