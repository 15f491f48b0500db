"""motmetrics' matching (MOTAccumulator, motmetrics 1.4) of one class, scene by scene, frame by frame.

Per class, scene and frame (frames with neither ground truth nor prediction do not count): centre distances in
xy, pairs at 2 m or more are not allowed; an object keeps the hypothesis it was last matched to (in this scene)
while that is present and within 2 m; the rest is a maximum-cardinality, minimum-distance assignment solved by
the same LAP routine motmetrics uses; a match to another hypothesis than the object's last one is an identity
switch; unmatched objects are misses, unmatched hypotheses false positives.

A class frame's distances are computed once per distinct set of kept boxes (`ClassFrame.view`), with
scikit-learn's formula on the kept boxes' own matrix (`center_distances`); a scene that keeps the same boxes
in its first frames as an earlier threshold resumes from that run's state (`SceneRuns`); frames without
ground truth or without kept boxes need no matching, a frame whose remaining allowed pairs are disjoint needs
no assignment solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nebp_lightning.eval.fast.loading import Scene


def center_distances(gt_xy: np.ndarray, pred_xy: np.ndarray) -> np.ndarray:
    """scikit-learn's ``euclidean_distances`` for float64 arrays without its input checks: the same operations
    in the same order (-2 X Y^T, + |x|^2, + |y|^2, clip at 0, sqrt), hence the same bits."""
    distances = -2 * (gt_xy @ pred_xy.T)
    distances += np.einsum("ij,ij->i", gt_xy, gt_xy)[:, None]
    distances += np.einsum("ij,ij->i", pred_xy, pred_xy)[None, :]
    np.maximum(distances, 0, out=distances)
    return np.sqrt(distances, out=distances)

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
