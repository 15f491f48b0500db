"""The BP tracker's parameters of a run: read from tracker.params_file or estimated on the training split
(with the input stage), the output policy, the file that repeats a run (tracker_params.yaml), the tracker;
the package's tracker config for scripts (`tracker_config`)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable, Mapping

from nebp_lightning.bp.params import ClassParams, load_class_params
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.input_stage import INPUT_STAGE_KEY, InputStage, estimate_input_stage
from nebp_lightning.data.resolve import DataPaths
from nebp_lightning.eval.output_policy import OUTPUT_POLICY_KEY, OutputPolicy
from nebp_lightning.progress import stage as progress_stage
from nebp_lightning.tasks.common import CONFIG_DIR, to_plain
from nebp_lightning.tracking import build_class_params, check_backend_params, make_tracker


log = logging.getLogger("nebp_lightning.cli")  # the name of these lines in the run logs
TUNING_KEY = "tuning"  # the section of a sweep's best_params.yaml naming the split it was tuned on


def tracker_config(backend: str, roi_half_width: float) -> dict[str, Any]:
    """conf/tracker/<backend>.yaml as Hydra composes it (its base included), the ROI filled in: for scripts
    that track without a Hydra command line."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("eval", overrides=[f"tracker={backend}", f"data.roi_half_width={roi_half_width}"])
    return to_plain(cfg.tracker)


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


def configured_params(tracker_cfg: Mapping, estimated: Mapping) -> dict[str, ClassParams]:
    """The per-class parameters of a tracker config over the values estimated from the training split."""
    return build_class_params(tracker_cfg["params"], tracker_cfg.get("classes"), estimated,
                              scale=tracker_cfg.get("scale"))


def configured_tracker(tracker_cfg: Mapping, estimated: Mapping, seed: int) -> MultiClassTracker:
    """The tracker of a tracker config, with the per-class values estimated from the training split."""
    check_backend_params(tracker_cfg)
    return make_tracker(tracker_cfg, configured_params(tracker_cfg, estimated), seed)
