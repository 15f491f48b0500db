"""``evaluate_fast``: the devkit's tracking evaluation of a submission (``TrackingEval``, config
``tracking_nips_2019``), computed fast.

It reads the same submission and data root as ``devkit.evaluate_tracking`` and writes the same
``metrics_summary.json`` and ``metrics_details.json`` (plus ``"evaluator": "fast"`` in the summary). It follows
nuscenes-devkit 1.2.0 with motmetrics 1.4 rule by rule (``loading``, ``matching``, ``metrics`` state the rules);
what it does differently is only how.

Speed: ground truth and predictions are read once (from an already opened ``NuScenes`` when given); the
matching and the thresholds reuse what an earlier threshold computed (``matching``, ``metrics``); ``workers``
spreads the classes over forked processes (on a machine whose cores are busy it gains nothing).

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
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from nebp_lightning.atomic import write_atomic
from nebp_lightning.errors import MissingFileError
from nebp_lightning.eval.fast.loading import Scene, load_scenes
from nebp_lightning.eval.fast.matching import class_frames
from nebp_lightning.eval.fast.metrics import evaluate_class, summarize_classes
from nebp_lightning.eval.protocol import devkit_config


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
    cfg = devkit_config()
    scenes, meta = load_scenes(nusc, dataroot, version, split, result_path, cfg)
    per_class = _evaluate_classes(scenes, cfg, workers)
    summary, details = summarize_classes(per_class, cfg, time.time() - start, meta)
    summary["evaluator"] = "fast"
    write_atomic(output_dir / "metrics_summary.json", json.dumps(summary, indent=2))
    write_atomic(output_dir / "metrics_details.json", json.dumps(details, indent=2))
    if verbose:
        print(f"fast evaluation of {result_path}: AMOTA {summary['amota']:.4f} in {summary['eval_time']:.1f} s")
    return summary
