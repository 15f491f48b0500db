"""What `eval.py` (and the validation of `train.py`) do, as plain functions of a composed config."""

from __future__ import annotations

import copy
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from omegaconf import DictConfig, OmegaConf

from nebp_lightning.atomic import write_atomic
from nebp_lightning.bp.params import ClassParams, load_class_params
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.input_stage import INPUT_STAGE_KEY, InputStage, estimate_input_stage
from nebp_lightning.data.resolve import DataPaths, resolve_data
from nebp_lightning.device import check_trainer_device, resolve_device
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.devkit import evaluate_tracking
from nebp_lightning.eval.output_policy import OUTPUT_POLICY_KEY, OutputPolicy
from nebp_lightning.eval.submission import TrackingSubmission, submission_meta
from nebp_lightning.hparams import METRIC_KEYS, axes, features_label, flatten, log_run, run_label, uses_bev_maps
from nebp_lightning.logs import report, to_run_log
from nebp_lightning.progress import stage as progress_stage
from nebp_lightning.tracking import (BACKEND_ONLY_PARAMS, TrackingStats, build_class_params, check_backend_params,
                                     check_processes, check_scene_batch, ignored_params, make_tracker,
                                     track_split)

log = logging.getLogger(__name__)
TUNING_KEY = "tuning"  # the section of a sweep's best_params.yaml naming the split it was tuned on
SELECTED_CHECKPOINT_FILE = "selected_checkpoint.json"  # train.py's OUT/: the checkpoint selected on validation


CONFIG_DIR = Path(__file__).resolve().parent / "conf"  # the Hydra configs of train.py and eval.py (pkg://nebp_lightning.conf)


def tracker_config(backend: str, roi_half_width: float) -> dict[str, Any]:
    """conf/tracker/<backend>.yaml as Hydra composes it (its base included), the ROI filled in: for scripts
    that track without a Hydra command line."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("eval", overrides=[f"tracker={backend}", f"data.roi_half_width={roi_half_width}"])
    return to_plain(cfg.tracker)


def to_plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def write_json(path: Path, content: Mapping) -> Path:
    """Atomic JSON write (atomic.write_atomic): an interrupted run never leaves half a file."""
    return write_atomic(path, json.dumps(content, indent=2, sort_keys=True))


def estimate_or_load_params(tracker_cfg: Mapping, stage_cfg: Mapping | None, train_source: Callable[[], Any],
                            out_dir: Path) -> tuple[dict[str, dict[str, Any]], InputStage | None]:
    """(per-class BP parameter values, input stage): from tracker.params_file, or estimated from the training
    split, the input stage first (on the raw detections) and the BP parameters on what the stage lets
    through; both are saved to out_dir/class_params.yaml. ({}, stage of the config alone) when neither
    applies. `train_source()` gives the training split's NuScenesSource or None, and is called only when an
    estimate is wanted."""
    from nebp_lightning.data.estimate import estimate_class_params, save_class_params

    stage_cfg = stage_cfg or {"enabled": False}
    params = load_class_params(tracker_cfg["params_file"]) if tracker_cfg.get("params_file") else None
    stage_values = params.pop(INPUT_STAGE_KEY, None) if params is not None else None
    for section in (OUTPUT_POLICY_KEY, TUNING_KEY):  # read by `output_policy` and `warn_if_tuned_on`
        (params or {}).pop(section, None)
    estimated = False
    source = None
    if stage_cfg.get("enabled", True) and stage_values is None and stage_cfg.get("estimate", True):
        source = train_source()
        if source is not None:
            with progress_stage(f"estimating the input stage from split {source.split!r}"):
                frames = [f for scene in source.scene_tokens for f in source.raw_frames(scene)]
                stage_values = estimate_input_stage(frames, float(stage_cfg.get("true_detection_cost", 50.0)),
                                                    bool(stage_cfg.get("cross_class", True))).as_dict()
            estimated = True
    stage = InputStage.from_config(stage_cfg, stage_values)
    if params is None and tracker_cfg.get("estimate", True):
        source = source or train_source()
        if source is not None:
            source.set_input_stage(stage)
            with progress_stage(f"estimating per-class BP parameters from split {source.split!r} "
                                f"({source.detections_path})"):
                params = estimate_class_params(source, outliers=bool(tracker_cfg.get("estimate_outliers", False)))
            estimated = True
    params = params or {}
    if estimated:
        saved = {**params, **({INPUT_STAGE_KEY: stage.as_dict()} if stage is not None else {})}
        save_class_params(saved, out_dir / "class_params.yaml")
    return params, stage


def estimated_params(paths: DataPaths, tracker_cfg: Mapping, out_dir: Path, stage_cfg: Mapping | None = None,
                     progress: bool = True) -> tuple[dict[str, dict[str, Any]], InputStage | None]:
    """`estimate_or_load_params` with the training split of resolved data paths (data.train_split)."""
    def train_source():
        if not (paths.train_split and paths.train_detections):
            return None
        from nebp_lightning.data.nuscenes import NuScenesSource

        return NuScenesSource(paths.dataroot, paths.version, paths.train_split, paths.train_detections,
                              paths.roi_half_width, progress=progress, label_gate=paths.label_gate)

    return estimate_or_load_params(tracker_cfg, stage_cfg, train_source, out_dir)


def output_policy(tracker_cfg: Mapping) -> OutputPolicy:
    """The output policy of a tracker config: the non-null fields of tracker.output_policy over the
    `output_policy` section of tracker.params_file (when it has one) over the defaults."""
    path = tracker_cfg.get("params_file")
    values = load_class_params(path).get(OUTPUT_POLICY_KEY) if path else None
    return OutputPolicy.from_config(tracker_cfg.get("output_policy"), values)


def warn_if_tuned_on(tracker_cfg: Mapping, paths: DataPaths) -> None:
    """Warn when the split being evaluated is the one tracker.params_file was tuned on (its AMOTA is then a
    tuning figure, not a result to report)."""
    path = tracker_cfg.get("params_file")
    tuning = load_class_params(path).get(TUNING_KEY) if path else None
    if tuning and tuning.get("split") == paths.split and tuning.get("dataroot") == str(paths.dataroot):
        message = (f"data.split={paths.split!r} is the split {path} was tuned on: its AMOTA is optimistic; "
                   f"report a held-out split")
        log.warning(message)
        print(f"warning: {message}")


def save_tracker_params(path: Path, params: Mapping, stage: InputStage | None, policy: OutputPolicy) -> Path:
    """Write what `tracker.params_file=path` needs to track exactly as this run did (with the same backend):
    every class's effective parameters, the input stage and the output
    policy (a sweep's best_params.yaml adds a `tuning` section: nebp_lightning.tuning)."""
    from dataclasses import asdict

    from nebp_lightning.data.estimate import save_class_params

    content = {name: {k: v for k, v in asdict(p).items() if k != "roi_half_width"} for name, p in params.items()}
    if stage is not None:
        content[INPUT_STAGE_KEY] = stage.as_dict()
    content[OUTPUT_POLICY_KEY] = policy.as_dict()
    return save_class_params(content, path, header="BP tracker parameters, input stage and output policy of a run "
                                                   "(tracker.params_file reads them)")


_REUSED: dict[str, Any] = {}  # eval.reuse_inputs: the evaluated split and the estimate, per config they depend on


def reused_inputs(key: Any, make: Callable[[], Any]) -> Any:
    """make() once per process for each key (JSON of the configs it depends on)."""
    text = json.dumps(key, sort_keys=True, default=str)
    if text not in _REUSED:
        _REUSED[text] = make()
    return _REUSED[text]


def configured_params(tracker_cfg: Mapping, estimated: Mapping) -> dict[str, ClassParams]:
    """The per-class parameters of a tracker config over the values estimated from the training split."""
    return build_class_params(tracker_cfg["params"], tracker_cfg.get("classes"), estimated,
                              scale=tracker_cfg.get("scale"))


def configured_tracker(tracker_cfg: Mapping, estimated: Mapping, seed: int) -> MultiClassTracker:
    """The tracker of a tracker config, with the per-class values estimated from the training split."""
    check_backend_params(tracker_cfg)
    return make_tracker(tracker_cfg, configured_params(tracker_cfg, estimated), seed)


def open_split(paths: DataPaths, input_stage: InputStage | None = None, progress: bool = True):
    from nebp_lightning.data.nuscenes import NuScenesSource

    return NuScenesSource(paths.dataroot, paths.version, paths.split, paths.detections, paths.roi_half_width,
                          input_stage, progress=progress, label_gate=paths.label_gate)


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
    evaluator = ("the fast devkit-exact evaluator" if eval_fast(cfg) else
                 "the devkit's TrackingEval (eval.fast=true gives the same counts in a fraction of the time)")
    with progress_stage(f"evaluating split {source.split!r} with {evaluator}", enabled=progress):
        metrics = evaluate_tracking(result_path, source.dataroot, source.version, source.split, out_dir,
                                    verbose=bool(cfg.get("verbose_devkit", False)), fast=eval_fast(cfg),
                                    nusc=source.nusc)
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


def format_metrics(metrics: Mapping[str, Any]) -> str:
    keys = METRIC_KEYS
    lines = [f"{'class':<12}" + "".join(f"{k:>9}" for k in keys)]
    rows = [("overall", metrics)] + sorted(metrics.get("per_class", {}).items())
    for name, values in rows:
        lines.append(f"{name:<12}" + "".join(
            f"{values[k]:>9d}" if isinstance(values[k], int) else f"{values[k]:>9.3f}" for k in keys))
    return "\n".join(lines)


def override_keys(overrides: Iterable[str]) -> list[str]:
    """The config keys or groups that command-line overrides set, in order: `tracker=particle` -> tracker,
    `+tracker.classes.car.gate_sigma=4` -> tracker.classes.car.gate_sigma, `model/scheduler=step` -> model/scheduler."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return [o.key_or_group for o in OverridesParser.create().parse_overrides(list(overrides))]


def _within(key: str, root: str) -> bool:
    return key == root or key.startswith((f"{root}.", f"{root}/"))


# Command-line keys that make eval.py with ckpt_path estimate the BP parameters and the input stage (or read
# them from the file) instead of taking the checkpoint's.
REESTIMATE_KEYS = ("data.train_split", "data.train_detections", "tracker.params_file", "tracker.estimate",
                   "tracker.estimate_outliers")


def refuse_model_overrides(keys: Iterable[str], ckpt_path: str) -> None:
    """eval.py with ckpt_path: the model (networks, feature switches, losses, optimizer) is the checkpoint's
    and cannot change once trained; a command-line `model...` override is refused, naming the key."""
    for key in keys:
        if _within(key, "model"):
            raise ConfigError(f"{key}: with ckpt_path={ckpt_path} the model is the checkpoint's (its networks and "
                              f"feature switches are fixed once trained, its training settings are spent); "
                              f"drop the override, or train a model with it (train.py)")


_MISSING = object()


def _copy_key(target: dict, source: Mapping, path: tuple[str, ...]) -> None:
    """target[path] = source[path] (dicts created on the way), or target's entry removed when source has none."""
    node: Any = source
    for part in path:
        node = node.get(part, _MISSING) if isinstance(node, Mapping) else _MISSING
    parent = target
    for part in path[:-1]:
        if not isinstance(parent.get(part), dict):
            parent[part] = {}
        parent = parent[part]
    if node is _MISSING:
        parent.pop(path[-1], None)
    else:
        parent[path[-1]] = copy.deepcopy(node)


def merged_tracker_cfg(checkpoint_cfg: Mapping, configured: Mapping, keys: Iterable[str]
                       ) -> tuple[dict[str, Any], list[str]]:
    """eval.py with ckpt_path: the tracker config the model was trained with, where each tracker key the
    command line sets comes from the composed config (`configured`): `tracker=particle` sets the backend
    and that backend's own parameters, `tracker/output_policy=X` the policy, `tracker.params_file` the
    file and the policy (null fields read from it); the ROI is always the data's. Returns (config, the
    dotted keys taken from the command line)."""
    merged = copy.deepcopy(dict(checkpoint_cfg))
    for name in ignored_params(merged.get("backend")):  # checkpoints written before these were null
        merged.setdefault("params", {})[name] = None
    paths: list[tuple[str, ...]] = []
    for key in keys:
        if key == "tracker":
            backend_keys = [("params", name) for names in BACKEND_ONLY_PARAMS.values() for name in names]
            paths += [("backend",), *backend_keys]
        elif _within(key, "tracker"):
            path = tuple(key[len("tracker") + 1:].replace("/", ".").split("."))
            paths += [path, ("output_policy",)] if path == ("params_file",) else [path]
    for path in [*paths, ("params", "roi_half_width")]:
        _copy_key(merged, configured, path)
    return merged, list(dict.fromkeys("tracker." + ".".join(path) for path in paths))


def checkpoint_tracker(cfg: DictConfig, hparams: Mapping, keys: list[str], paths: DataPaths, out_dir: Path,
                       progress: bool) -> tuple[MultiClassTracker, InputStage | None, OutputPolicy, dict]:
    """eval.py with ckpt_path: (tracker, input stage, output policy, tracker config) where the command line wins over the
    checkpoint for the tracker's backend and parameters, the seed and the data (its train split or a
    tracker.params_file re-estimate the BP parameters and the input stage); logs one line per setting
    saying where it came from."""
    ckpt = cfg.ckpt_path
    networks = dict(hparams["networks"])
    if hparams.get("bev_available", True) and uses_bev_maps(networks) and paths.bev in (None, "none", "None", ""):
        raise ConfigError(f"data.bev={paths.bev}: the networks of ckpt_path={ckpt} were trained with the shape and "
                          f"heat features of BEV maps; give the data's maps (data.bev=DIR), or evaluate a model "
                          f"trained with data.bev=none")
    tracker_cfg, from_command_line = merged_tracker_cfg(hparams["tracker"], to_plain(cfg.tracker), keys)
    seed = int(cfg.seed) if "seed" in keys else int(hparams.get("seed", 0))
    configured_tracker(tracker_cfg, {}, seed)  # a bad tracker config fails before class_params.yaml
    stage_cfg = to_plain(cfg.get("input_stage"))
    lines = [f"networks from the checkpoint {ckpt}: {networks}",
             f"tracker.backend={tracker_cfg.get('backend')} from the "
             + ("command line" if "tracker.backend" in from_command_line else "checkpoint")]
    lines += [f"{key}={OmegaConf.select(cfg, key)} from the command line" for key in from_command_line
              if key != "tracker.backend"]
    lines.append("the other tracker settings from the checkpoint")
    lines.append(f"seed={seed} from the " + ("command line" if "seed" in keys else "checkpoint"))
    data_keys = [key for key in keys if _within(key, "data")]
    lines.append(f"data: split {paths.split!r} of {paths.dataroot} from the "
                 + (f"command line ({', '.join(data_keys)})" if data_keys else "config (a checkpoint holds no data)"))
    reestimate = [key for key in keys if key in REESTIMATE_KEYS]
    if reestimate:
        estimated, stage = estimated_params(paths, tracker_cfg, out_dir, stage_cfg, progress)
        lines.append(f"BP parameters and input stage from the command line ({', '.join(reestimate)}): "
                     + (f"read from {tracker_cfg['params_file']}" if tracker_cfg.get("params_file")
                        else f"estimated on split {paths.train_split!r}" if paths.train_split else "the config's"))
    else:
        estimated = hparams.get("class_params") or {}
        stage = InputStage.from_config(stage_cfg, hparams.get("input_stage"))
        lines.append("BP parameters and input stage from the checkpoint (estimated on its training split)")
    stage_keys = [key for key in keys if _within(key, "input_stage")]
    if stage_keys:
        lines.append(f"input stage settings from the command line: {', '.join(stage_keys)}")
    for line in lines:
        log.info(line)
    params = configured_params(tracker_cfg, estimated)
    return make_tracker(tracker_cfg, params, seed), stage, output_policy(tracker_cfg), tracker_cfg


def trained_lr(ckpt_path: str) -> float | None:
    """The learning rate a checkpoint was trained with (its optimizer's initial one), None if it holds none."""
    from nebp_lightning.lit.checkpoint import read_checkpoint

    groups = [g for state in read_checkpoint(ckpt_path).get("optimizer_states") or [] for g in state["param_groups"]]
    return float(groups[0].get("initial_lr", groups[0]["lr"])) if groups else None


def run_eval(cfg: DictConfig, out_dir: Path, overrides: list[str] | None = None) -> dict[str, Any]:
    """eval.py: track the split with BP (NEBP+ from ckpt_path, or the ground-truth oracle of `oracle`) on
    eval.device, write the three files, print the metrics and return them; with eval.evaluate=false only the
    submission and the stats, and {} (nothing evaluated). `overrides`: the command line's (Hydra's task
    overrides); with ckpt_path they decide which settings come from the command line and which from the
    checkpoint."""
    apply_threads(cfg)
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


def drop_affinity_term(module, ckpt_path: str) -> None:
    """eval.affinity=false: the checkpoint's NEBP+ networks without their affinity network, so f_rho = 0 and
    the messages are enhanced by the false-alarm coefficient alone (paper Sec. III-C with relu(f_rho) = 0)."""
    if getattr(module.networks, "affinity", None) is None:
        raise ConfigError(f"eval.affinity=false: the networks of ckpt_path={ckpt_path} have no affinity network of "
                          "NEBP+ to remove (an NEBP GNN, or a row trained without it)")
    module.networks.affinity, module.networks.use_affinity = None, False


def apply_threads(cfg: DictConfig) -> None:
    import torch

    threads = cfg.get("torch_threads")
    if threads:
        torch.set_num_threads(int(threads))


def make_datamodule(cfg: DictConfig):
    from nebp_lightning.data.datamodule import SceneWindowDataModule

    data = to_plain(cfg.data)
    data.setdefault("shard_val", True)
    return SceneWindowDataModule(**data)


def _instantiate_group(node) -> list:
    import hydra

    if not node:
        return []
    return [hydra.utils.instantiate(item) for item in node.values() if item is not None and "_target_" in item]


def train_callbacks(cfg: DictConfig, has_logger: bool = True) -> list:
    """cfg.callbacks, without the progress bar when trainer.enable_progress_bar=false and without the
    learning-rate monitor when there is no logger (logger=none): Lightning refuses either combination."""
    from lightning.pytorch.callbacks import LearningRateMonitor, ProgressBar

    callbacks = _instantiate_group(cfg.get("callbacks"))
    if not cfg.trainer.get("enable_progress_bar", True):
        callbacks = [callback for callback in callbacks if not isinstance(callback, ProgressBar)]
    if not has_logger:
        callbacks = [callback for callback in callbacks if not isinstance(callback, LearningRateMonitor)]
    return callbacks


def train_hparams(cfg: DictConfig, tracker_cfg: Mapping, bev_available: bool, overrides: list[str]) -> dict[str, Any]:
    """The HPARAMS columns of a training run (nebp_lightning.hparams): the ablation axes and tags, the run's
    label (as collect_results.py names its row), the task, the flattened model, tracker, data and input-stage
    configs."""
    model = to_plain(cfg.model)
    run = axes(features_label(model.get("networks"), bev_available=bev_available), (model.get("loss") or {}).get("u"),
               (model.get("optimizer") or {}).get("lr"), tracker_cfg, int(cfg.seed), cfg.get("tags"))
    return {**run, "run": run_label(cfg.get("task_name"), overrides), "task": cfg.get("task_name"),
            **flatten({k: to_plain(cfg[k]) for k in ("model", "tracker", "data", "input_stage") if k in cfg})}


def held_out_source(datamodule):
    """The test split of a training run (data.test_split), checked before any training; None without one."""
    if not datamodule.test_split:
        return None
    if datamodule.test_split in (datamodule.split, datamodule.train_split):
        raise ConfigError(f"data.test_split={datamodule.test_split!r} is also data.split or data.train_split: a "
                          f"held-out report needs a split that neither training nor checkpoint selection sees "
                          f"(or data.test_split=null for none)")
    try:
        source = datamodule.test_source
    except ValueError as err:  # e.g. a split without scenes (on the embedded data: num_test_scenes=0)
        raise ConfigError(f"data.test_split={datamodule.test_split!r}: {err} (or data.test_split=null for no "
                          f"held-out report)") from err
    if not source.has_annotations:
        raise ConfigError(f"data.test_split={datamodule.test_split!r} has no annotations: no metrics to report")
    return source


def report_held_out(cfg: DictConfig, module, source, out_dir: Path, loggers, step: int) -> dict[str, Any]:
    """Track and evaluate the test split with `module` exactly as `eval.py ckpt_path=... data.split=TEST`
    does, into out_dir (tracking_results.json, metrics_summary.json, tracking_stats.json), and log the
    metrics as TensorBoard `test/*` scalars."""
    import math

    module.eval()
    tracker = module.make_tracker()
    metrics, _ = track_and_evaluate(cfg, out_dir, tracker, source, module.enhancer_factory(tracker),
                                    bool(cfg.get("progress", True)), module.output_policy)
    values = {f"test/{key}": float(metrics[key]) for key in METRIC_KEYS}
    values.update({f"test_{key}/{name}": float(per[key]) for name, per in metrics.get("per_class", {}).items()
                   for key in ("amota", "amotp", "ids", "recall") if math.isfinite(float(per[key]))})
    for logger in loggers:
        logger.log_metrics(values, step=step)
        logger.finalize("success")
    return metrics


def build_training(cfg: DictConfig, out_dir: Path):
    """The set-up of train.py up to the model: data module (fit), held-out source, BP parameters and input
    stage estimated on the train split (written to out_dir), the LightningModule. Returns (datamodule, model,
    test_source, tracker_cfg, bev_available)."""
    import hydra
    import lightning

    from nebp_lightning.lit.enhancer import make_bev_source

    if cfg.get("oracle"):
        raise ConfigError("experiment=oracle (oracle=...) has nothing to train: run eval.py experiment=oracle")
    check_trainer_device(to_plain(cfg.trainer))  # trainer=gpu without a GPU: one line, before any data is read
    if cfg.get("ckpt_path"):
        from nebp_lightning.lit.checkpoint import read_checkpoint

        read_checkpoint(cfg.ckpt_path)  # fails here, naming the file, rather than in Lightning after the set-up
    apply_threads(cfg)
    lightning.seed_everything(int(cfg.seed), workers=True)
    datamodule = make_datamodule(cfg)
    datamodule.prepare_data()
    datamodule.setup("fit")
    _ = datamodule.val_source  # parsed and checked now: bad data fails before a file is written
    test_source = held_out_source(datamodule)
    tracker_cfg = to_plain(cfg.tracker)
    configured_tracker(tracker_cfg, {}, int(cfg.seed))  # a bad tracker config fails before class_params.yaml
    tracker_cfg["output_policy"] = output_policy(tracker_cfg).as_dict()  # a params file's policy included
    estimated, stage = estimate_or_load_params(tracker_cfg, to_plain(cfg.get("input_stage")),
                                               lambda: datamodule.train_source, out_dir)
    datamodule.set_input_stage(stage)
    if test_source is not None:
        test_source.set_input_stage(stage)
    bev_available = datamodule.bev not in (None, "none", "None", "")
    bev = make_bev_source(datamodule.bev, datamodule.dataroot)  # the encoder's input widths come from the maps
    model = hydra.utils.instantiate(cfg.model, tracker=tracker_cfg, class_params=estimated,
                                    bev_available=bev_available, fast_eval=eval_fast(cfg),
                                    input_stage=stage.as_dict() if stage is not None else None,
                                    shape_channels=bev.shape_channels, heat_channels=bev.heat_channels,
                                    heat_layout=None if bev.heat_layout is None else list(bev.heat_layout))
    model.output_dir = out_dir
    return datamodule, model, test_source, tracker_cfg, bev_available


def run_train(cfg: DictConfig, out_dir: Path, overrides: list[str] | None = None) -> dict[str, Any]:
    """train.py: estimate BP parameters on the train split, fit NEBP+, validate the best checkpoint (selected on
    data.split) and report it on the held-out data.test_split (OUT/test/). Returns the validation metrics."""
    import hydra

    datamodule, model, test_source, tracker_cfg, bev_available = build_training(cfg, out_dir)
    loggers = _instantiate_group(cfg.get("logger"))
    trainer = hydra.utils.instantiate(cfg.trainer, callbacks=train_callbacks(cfg, bool(loggers)),
                                      logger=loggers or False)
    trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))

    metrics = getattr(model, "last_val_metrics", None)
    checkpoint = trainer.checkpoint_callback
    best = checkpoint.best_model_path if checkpoint is not None and checkpoint.best_model_path else None
    if trainer.is_global_zero:  # for a sweep's best trial (nebp_lightning.tuning.BestTraining)
        score = checkpoint.best_model_score if best else None
        write_json(out_dir / SELECTED_CHECKPOINT_FILE,
                   {"checkpoint": best, "monitor": checkpoint.monitor if best else None,
                    "score": None if score is None else float(score)})
    if cfg.get("final_validation", True) and not trainer.fast_dev_run:
        model.final_validation = True
        model.run_hparams = train_hparams(cfg, tracker_cfg, bev_available, overrides or [])
        trainer.validate(model, datamodule=datamodule, ckpt_path=best, verbose=False)
        metrics = model.last_val_metrics
        if trainer.is_global_zero:
            log.info("final validation of %s written to %s", best or "the last weights", out_dir)
    if metrics is None:
        raise RuntimeError("training ran no validation: no metrics to report")
    test_metrics = None
    if test_source is not None and not trainer.fast_dev_run and trainer.is_global_zero:
        from nebp_lightning.lit.checkpoint import load_module

        device = trainer.strategy.root_device  # the trainer's (Lightning moves the model back to the CPU after fit)
        selected = load_module(best, datamodule.bev, datamodule.dataroot, device) if best else model.to(device)
        log.info("held-out report of %s on split %r", best or "the last weights", test_source.split)
        test_metrics = report_held_out(cfg, selected, test_source, out_dir / "test", trainer.loggers,
                                       trainer.global_step)
    if trainer.is_global_zero:
        report(f"validation split {datamodule.split!r} (checkpoint selection):\n{format_metrics(metrics)}")
        if test_metrics is not None:
            report(f"held-out test split {test_source.split!r}:\n{format_metrics(test_metrics)}")
        report(f"results in {out_dir}")
    return metrics
