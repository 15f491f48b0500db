"""What `eval.py` (and the validation of `train.py`) do, as plain functions of a composed config."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig, OmegaConf

from nebp_lightning.bp.params import ClassParams, load_class_params
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.resolve import DataPaths, resolve_data
from nebp_lightning.eval.devkit import evaluate_tracking
from nebp_lightning.eval.submission import TrackingSubmission
from nebp_lightning.tracking import TrackingStats, build_class_params, track_scenes

log = logging.getLogger(__name__)


def to_plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def write_json(path: Path, content: Mapping) -> Path:
    """Atomic JSON write (temp file, then rename): an interrupted run never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(content, indent=2, sort_keys=True))
    tmp.replace(path)
    return path


def estimated_params(paths: DataPaths, tracker_cfg: Mapping, out_dir: Path) -> dict[str, dict[str, float]]:
    """Per-class parameters from tracker.params_file, or estimated from data.train_split (saved to out_dir)."""
    if tracker_cfg.get("params_file"):
        return load_class_params(tracker_cfg["params_file"])
    if not (tracker_cfg.get("estimate", True) and paths.train_split and paths.train_detections):
        return {}
    from nebp_lightning.data.estimate import estimate_class_params, save_class_params
    from nebp_lightning.data.nuscenes import NuScenesSource

    log.info("Estimating per-class BP parameters from split %r (%s)", paths.train_split, paths.train_detections)
    source = NuScenesSource(paths.dataroot, paths.version, paths.train_split, paths.train_detections,
                            paths.roi_half_width)
    params = estimate_class_params(source)
    save_class_params(params, out_dir / "class_params.yaml")
    return params


def class_params_from_config(cfg: DictConfig, paths: DataPaths, out_dir: Path) -> dict[str, ClassParams]:
    tracker_cfg = to_plain(cfg.tracker)
    estimated = estimated_params(paths, tracker_cfg, out_dir)
    return build_class_params(tracker_cfg["params"], tracker_cfg.get("classes"), estimated)


def make_tracker(cfg: DictConfig, params: Mapping[str, ClassParams]) -> MultiClassTracker:
    backend = cfg.tracker.get("backend", "particle")
    if backend == "particle":
        return MultiClassTracker(params, motion_model=cfg.tracker.motion_model, seed=int(cfg.seed))
    if backend == "gaussian":
        from nebp_lightning.bp.gaussian import GaussianMultiClassTracker

        return GaussianMultiClassTracker(params, motion_model=cfg.tracker.motion_model)
    raise ValueError(f"tracker.backend must be 'particle' or 'gaussian', got {backend!r}")


def open_split(paths: DataPaths):
    from nebp_lightning.data.nuscenes import NuScenesSource

    return NuScenesSource(paths.dataroot, paths.version, paths.split, paths.detections, paths.roi_half_width)


def track_and_evaluate(cfg: DictConfig, out_dir: Path, tracker: MultiClassTracker, source, enhance_for=None,
                       progress: bool = True) -> tuple[dict[str, Any], dict[str, float]]:
    """Track every scene of the split, write the submission and stats, run the devkit. Returns (metrics, stats)."""
    submission = TrackingSubmission(source.sample_tokens())
    scenes = [(token, source.frames(token)) for token in source.scene_tokens]
    stats: TrackingStats = track_scenes(scenes, tracker, submission, float(cfg.tracker.submit_threshold),
                                        enhance_for=enhance_for, progress=progress)
    result_path = submission.write(out_dir / "tracking_results.json")
    write_json(out_dir / "tracking_stats.json", stats.as_dict())
    metrics = evaluate_tracking(result_path, source.dataroot, source.version, source.split, out_dir,
                                verbose=bool(cfg.get("verbose_devkit", False)),
                                score_decimals=cfg.get("score_decimals"))
    return metrics, stats.as_dict()


def format_metrics(metrics: Mapping[str, Any]) -> str:
    keys = ("amota", "amotp", "mota", "ids", "recall")
    lines = [f"{'class':<12}" + "".join(f"{k:>9}" for k in keys)]
    rows = [("overall", metrics)] + sorted(metrics.get("per_class", {}).items())
    for name, values in rows:
        lines.append(f"{name:<12}" + "".join(
            f"{values[k]:>9d}" if isinstance(values[k], int) else f"{values[k]:>9.3f}" for k in keys))
    return "\n".join(lines)


def run_eval(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """eval.py: track the split with BP (or NEBP+ from ckpt_path), write the three files, print the metrics."""
    paths = resolve_data(to_plain(cfg.data))
    params = class_params_from_config(cfg, paths, out_dir)
    tracker = make_tracker(cfg, params)
    enhance_for = None
    if cfg.get("ckpt_path"):
        from nebp_lightning.lit.module import load_enhancer

        enhance_for = load_enhancer(cfg.ckpt_path, paths, tracker)
    elif cfg.get("model") is not None and cfg.model.get("use_affinity", False) | cfg.model.get("use_false_alarm", False):
        raise ValueError("experiment with networks needs ckpt_path=CKPT (a checkpoint written by train.py)")
    source = open_split(paths)
    metrics, stats = track_and_evaluate(cfg, out_dir, tracker, source, enhance_for, bool(cfg.get("progress", True)))
    print(format_metrics(metrics))
    print(f"tracking: {stats['frames']} frames in {stats['tracking_seconds']:.1f} s "
          f"({stats['frames_per_second']:.1f} frames/s), peak RSS {stats['peak_rss_mb']:.0f} MB")
    print(f"results in {out_dir}")
    return metrics
