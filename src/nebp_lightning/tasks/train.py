"""train.py's task (`run_train`): the data module, the model and its BP parameters (`build_training`), the
trainer's callbacks, the HPARAMS of a training run, the held-out report of the selected checkpoint."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig

from nebp_lightning.device import check_trainer_device
from nebp_lightning.errors import ConfigError
from nebp_lightning.hparams import METRIC_KEYS, axes, features_label, flatten, run_label
from nebp_lightning.logs import report
from nebp_lightning.tasks.common import _instantiate_group, apply_threads, format_metrics, to_plain, write_json
from nebp_lightning.tasks.checkpoint_settings import SELECTED_CHECKPOINT_FILE
from nebp_lightning.tasks.evaluate import eval_fast, track_and_evaluate
from nebp_lightning.tasks.tracker_params import configured_tracker, estimate_or_load_params, output_policy


log = logging.getLogger("nebp_lightning.cli")  # the name of these lines in the run logs


def make_datamodule(cfg: DictConfig):
    from nebp_lightning.data.datamodule import SceneWindowDataModule

    data = to_plain(cfg.data)
    data.setdefault("shard_val", True)
    return SceneWindowDataModule(**data)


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
