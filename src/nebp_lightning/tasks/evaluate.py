"""eval.py's task (`run_eval`): track a split with BP, NEBP+ from a checkpoint or the oracle, write the
submission and evaluate it (`track_and_evaluate`, also train.py's held-out report), the eval.* keys."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.input_stage import InputStage
from nebp_lightning.data.resolve import DataPaths, resolve_data
from nebp_lightning.device import resolve_device
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.devkit import evaluate_tracking
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.eval.submission import TrackingSubmission, submission_meta
from nebp_lightning.hparams import METRIC_KEYS, axes, features_label, flatten, log_run, run_label
from nebp_lightning.logs import report, to_run_log
from nebp_lightning.progress import stage as progress_stage
from nebp_lightning.tasks.checkpoint_settings import (checkpoint_file, checkpoint_tracker, drop_affinity_term,
                                                      override_keys, refuse_model_overrides, trained_lr)
from nebp_lightning.tasks.common import (_instantiate_group, apply_threads, format_metrics, reused_inputs, to_plain,
                                         write_json)
from nebp_lightning.tasks.tracker_params import (configured_params, configured_tracker, estimated_params, output_policy,
                                                 save_tracker_params, warn_if_tuned_on)
from nebp_lightning.tracking import (TrackingStats, check_processes, check_scene_batch, make_tracker,
                                     track_split)


log = logging.getLogger("nebp_lightning.cli")  # the name of these lines in the run logs


def open_split(paths: DataPaths, input_stage: InputStage | None = None, progress: bool = True):
    from nebp_lightning.data.nuscenes import NuScenesSource

    return NuScenesSource(paths.dataroot, paths.version, paths.split, paths.detections, paths.roi_half_width,
                          input_stage, progress=progress, label_gate=paths.label_gate)


FAST_HINT = "the devkit's TrackingEval: eval.fast=true gives identical counts in a fraction of the time"


def track_and_evaluate(cfg: DictConfig, out_dir: Path, tracker: MultiClassTracker, source, enhance_for=None,
                       progress: bool = True, policy: OutputPolicy | None = None
                       ) -> tuple[dict[str, Any] | None, dict[str, float]]:
    """Track every scene of the split, write the submission of `policy` (default: tracker.output_policy)
    with the meta of eval.meta, and the stats, evaluate (the devkit, or the fast evaluator with
    eval.fast=true). Returns (metrics, stats); metrics None with eval.evaluate=false (nothing evaluated)."""
    submission = TrackingSubmission(source.sample_tokens(), eval_meta(cfg))
    policy = policy or OutputPolicy.from_config(to_plain(cfg.tracker).get("output_policy"))
    processes = OmegaConf.select(cfg, "eval.processes", default=1)
    scene_batch = check_scene_batch(OmegaConf.select(cfg, "eval.scene_batch", default=1), enhance_for is not None,
                                    to_plain(cfg.tracker).get("backend"))
    start = time.perf_counter()
    stats: TrackingStats = track_split(source, tracker, submission, policy, enhance_for, progress, processes,
                                       scene_batch)
    over = f" over {processes} processes" if processes != 1 else ""
    tracked = f"frames built and tracked in {time.perf_counter() - start:.1f} s{over}"
    if progress:
        print(tracked, file=sys.stderr, flush=True)
    to_run_log(tracked)
    result_path = submission.write(out_dir / "tracking_results.json")
    write_json(out_dir / "tracking_stats.json", stats.as_dict())
    if not eval_evaluate(cfg):
        return None, stats.as_dict()
    evaluator = "the fast devkit-exact evaluator" if eval_fast(cfg) else "the devkit's TrackingEval"
    if not eval_fast(cfg):
        if progress:
            print(FAST_HINT, file=sys.stderr, flush=True)
        to_run_log(FAST_HINT)
    with progress_stage(f"evaluating split {source.split!r} with {evaluator}", enabled=progress):
        metrics = evaluate_tracking(result_path, source.dataroot, source.version, source.split, out_dir,
                                    verbose=bool(cfg.get("verbose_devkit", False)), fast=eval_fast(cfg),
                                    nusc=source.nusc, progress=progress)
    return metrics, stats.as_dict()


def eval_fast(cfg: DictConfig) -> bool:
    """eval.fast: the fast devkit-exact evaluator instead of the devkit's TrackingEval (false when absent)."""
    return bool(OmegaConf.select(cfg, "eval.fast", default=False))


def eval_evaluate(cfg: DictConfig) -> bool:
    """eval.evaluate: evaluate the written submission (true when absent); false: the submission alone, for a
    split without annotations (nuScenes test)."""
    value = OmegaConf.select(cfg, "eval.evaluate", default=True)
    if not isinstance(value, bool):
        raise ConfigError(f"eval.evaluate={value!r}: must be true or false")
    return value


def eval_render_curves(cfg: DictConfig) -> bool:
    """eval.render_curves: draw the devkit's per-class metric curves into OUT/plots/ (false when absent)."""
    value = OmegaConf.select(cfg, "eval.render_curves", default=False)
    if not isinstance(value, bool):
        raise ConfigError(f"eval.render_curves={value!r}: must be true or false")
    return value


def eval_meta(cfg: DictConfig) -> dict[str, bool]:
    """eval.meta: the submission's meta flags (use_lidar, use_camera, ...; LiDAR-only when absent)."""
    return submission_meta(to_plain(OmegaConf.select(cfg, "eval.meta", default=None)))


def eval_device(cfg: DictConfig):
    """eval.device as a torch device (cpu when absent), checked against this machine (`device.resolve_device`)."""
    return resolve_device(OmegaConf.select(cfg, "eval.device", default="cpu"))


def check_annotated(source, paths: DataPaths) -> None:
    """eval.evaluate=true needs the annotations of the tracked split: a split without any (nuScenes test) is
    a ConfigError naming it, before anything is tracked or written."""
    if not source.has_annotations:
        raise ConfigError(f"data.split={paths.split!r} of {paths.dataroot / paths.version} has no annotations: "
                          f"nothing to evaluate against; eval.evaluate=false writes its submission without "
                          f"evaluating it")


def run_eval(cfg: DictConfig, out_dir: Path, overrides: list[str] | None = None) -> dict[str, Any]:
    """eval.py: track the split with BP (NEBP+ from ckpt_path: a checkpoint file or a train.py run directory, or
    the ground-truth oracle of `oracle`) on eval.device, write the three files, print the metrics and return
    them; with eval.evaluate=false only the submission and the stats, and {} (nothing evaluated). `overrides`:
    the command line's (Hydra's task overrides); with ckpt_path they decide which settings come from the
    command line and which from the checkpoint."""
    apply_threads(cfg)
    if cfg.get("ckpt_path"):
        chosen = checkpoint_file(cfg.ckpt_path)
        if chosen != cfg.ckpt_path:
            log.info("ckpt_path=%s: the checkpoint the run selected on validation, %s", cfg.ckpt_path, chosen)
            cfg.ckpt_path = chosen
    processes = OmegaConf.select(cfg, "eval.processes", default=1)
    check_processes(processes)
    check_scene_batch(OmegaConf.select(cfg, "eval.scene_batch", default=1),
                      cfg.get("ckpt_path") is not None or cfg.get("oracle") is not None,
                      OmegaConf.select(cfg, "tracker.backend"))
    device, evaluate = eval_device(cfg), eval_evaluate(cfg)
    eval_meta(cfg)  # a bad flag fails before any data is read
    if eval_render_curves(cfg) and not evaluate:
        raise ConfigError("eval.render_curves=true draws the evaluation's curves: it needs eval.evaluate=true")
    if device.type != "cpu" and processes != 1:
        raise ConfigError(f"eval.processes={processes} forks CPU worker processes and a CUDA context does not "
                          f"survive a fork; with eval.device={OmegaConf.select(cfg, 'eval.device')} use "
                          f"eval.processes=1")
    paths = resolve_data(to_plain(cfg.data))
    progress = bool(cfg.get("progress", True))
    reuse = bool(OmegaConf.select(cfg, "eval.reuse_inputs", default=False))
    # The evaluated split first (its detections parsed and checked): bad data fails before a file is written.
    source = (reused_inputs(["split", to_plain(cfg.data)], lambda: open_split(paths, None, progress)) if reuse
              else open_split(paths, None, progress))
    if evaluate:
        check_annotated(source, paths)
    enhance_for, policy = None, None
    stage_cfg = to_plain(cfg.get("input_stage"))
    oracle = to_plain(cfg.get("oracle"))
    if oracle and (cfg.get("ckpt_path") or cfg.get("model") is not None):
        raise ConfigError("experiment=oracle replaces the networks by the ground truth: it takes no ckpt_path "
                          "and no model")
    keep_affinity = OmegaConf.select(cfg, "eval.affinity", default=True)
    if not isinstance(keep_affinity, bool):
        raise ConfigError(f"eval.affinity={keep_affinity!r}: must be true or false")
    if not keep_affinity and not cfg.get("ckpt_path"):
        raise ConfigError("eval.affinity=false removes the affinity term of a trained NEBP+ checkpoint: it needs "
                          "ckpt_path=CKPT")
    if cfg.get("ckpt_path"):
        from nebp_lightning.lit.checkpoint import load_module

        keys = override_keys(overrides or [])
        refuse_model_overrides(keys, cfg.ckpt_path)
        module = load_module(cfg.ckpt_path, paths.bev, paths.dataroot, device)
        features = features_label(module.hparams["networks"], bev_available=module.hparams.get("bev_available", True))
        if not keep_affinity:
            drop_affinity_term(module, cfg.ckpt_path)
            features += "-no_affinity_term"
        tracker, stage, policy, tracker_cfg = checkpoint_tracker(cfg, module.hparams, keys, paths, out_dir, progress)
        tracker.to(device)
        enhance_for = module.enhancer_factory(tracker)
        run = axes(features, (module.hparams.get("loss") or {}).get("u"), trained_lr(cfg.ckpt_path), tracker_cfg,
                   tracker.seed, cfg.get("tags"))
    elif cfg.get("model") is not None:
        raise ConfigError("eval.py with a trained model (experiment=nebp_plus or an ablation) needs "
                          "ckpt_path=CKPT, a checkpoint written by train.py")
    else:
        tracker_cfg = to_plain(cfg.tracker)
        configured_tracker(tracker_cfg, {}, int(cfg.seed))  # a bad tracker config fails before class_params.yaml
        policy = output_policy(tracker_cfg)

        def estimate():
            return estimated_params(paths, tracker_cfg, out_dir, stage_cfg, progress)

        key = ["estimate", to_plain(cfg.data), stage_cfg, tracker_cfg.get("params_file"), tracker_cfg.get("estimate", True),
               tracker_cfg.get("estimate_outliers", False)]
        estimated, stage = reused_inputs(key, estimate) if reuse else estimate()
        params = configured_params(tracker_cfg, estimated)
        save_tracker_params(out_dir / "tracker_params.yaml", params, stage, policy)
        warn_if_tuned_on(tracker_cfg, paths)
        tracker = make_tracker(tracker_cfg, params, int(cfg.seed)).to(device)
        if oracle:
            from nebp_lightning.oracle import OracleEnhancer

            enhance_for = OracleEnhancer(tracker, **oracle, seed=int(cfg.seed), label_gate=paths.label_gate)
        run = axes(features_label(None, oracle), None, None, tracker_cfg, int(cfg.seed), cfg.get("tags"))
    source.set_input_stage(stage)
    if oracle and not source.has_annotations:
        raise ConfigError(f"experiment=oracle needs the annotations of data.split={paths.split!r}: it has none")
    metrics, stats = track_and_evaluate(cfg, out_dir, tracker, source, enhance_for, progress, policy)
    tracking_line = (f"tracking: {stats['frames']} frames in {stats['tracking_seconds']:.1f} s "
                     f"({stats['frames_per_second']:.1f} frames/s), peak RSS {stats['peak_rss_mb']:.0f} MB")
    if metrics is None:
        log.info("submission %s written, not evaluated (eval.evaluate=false): %d samples of split %r, meta %s",
                 out_dir / "tracking_results.json", len(source.sample_tokens()), paths.split, eval_meta(cfg))
        report(tracking_line)
        report(f"results in {out_dir}")
        return {}
    if eval_render_curves(cfg):
        from nebp_lightning.eval.curves import render_curves

        drawn = render_curves(out_dir)
        log.info("the devkit's per-class curves: %d figures in %s", len(drawn), drawn[0].parent)
    values = {f"hp/{key}": float(metrics[key]) for key in METRIC_KEYS}
    if paths.test_split and paths.split == paths.test_split:  # the held-out split: the column of train.py's OUT/test
        values.update({f"test/{key}": float(metrics[key]) for key in METRIC_KEYS})
    loggers = _instantiate_group(cfg.get("logger"))
    log_run(loggers, {**run, "run": run_label(cfg.get("task_name"), overrides or []), "task": cfg.get("task_name"),
                      **flatten({"tracker": tracker_cfg, "data": to_plain(cfg.data), "input_stage": stage_cfg})}, values)
    for logger in loggers:
        logger.finalize("success")
    report(format_metrics(metrics), f"metrics of split {paths.split!r}")
    report(tracking_line)
    report(f"results in {out_dir}")
    return metrics
