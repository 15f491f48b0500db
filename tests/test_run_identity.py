"""Runs keep their identity: a debug config keeps the experiment in the run's directory, label and
collect_results.py row; paths.root moves every run and sweep; every run writes one HPARAMS schema (a training
run's columns and an eval run's alike, `run`, `task` and the ablation axes first); validation of part of a
split says so."""

import json
import logging
from types import SimpleNamespace

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from test_collect_results import load_script
from test_eval_cli import hparams_table

import nebp_lightning.commands  # noqa: F401  (the resolvers of conf/hydra/*.yaml)
from nebp_lightning.cli import CONFIG_DIR, to_plain, train_hparams
from nebp_lightning.hparams import LEADING, columns, flatten, run_label, summaries


def composed(command, overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(command, overrides=overrides, return_hydra_config=True)


def test_debug_runs_of_two_experiments_keep_apart_in_names_labels_and_rows(tmp_path):
    collect = load_script()
    runs = []
    for seed, experiment in enumerate(("nebp_plus", "ablation_false_alarm_only")):
        overrides = [f"experiment={experiment}", "debug=limit"]
        cfg = composed("train", overrides)
        assert cfg.task_name == experiment
        assert OmegaConf.select(cfg, "hydra.run.dir").startswith(f"outputs/debug/{experiment}/runs/")
        assert run_label(cfg.task_name, overrides) == f"{experiment} debug=limit"
        run = tmp_path / experiment
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"task_name": cfg.task_name, "seed": seed,
                                                                    "data": {"split": "synth_val"}}))
        (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
        (run / "metrics_summary.json").write_text(json.dumps({"amota": 0.5 + seed / 10, "amotp": 1.0, "ids": 0,
                                                              "recall": 0.6}))
        runs.append(collect.load_run(run, "val"))
    rows = collect.table_rows(runs)
    assert sorted(row.label for row in rows) == ["ablation_false_alarm_only debug=limit", "nebp_plus debug=limit"]
    assert all(len(row.seeds) == 1 for row in rows)  # not one row of two seeds


@pytest.mark.parametrize("command,overrides", [
    ("train", ["experiment=nebp_plus"]), ("train", ["experiment=nebp_plus", "debug=fdr"]),
    ("eval", ["experiment=bp"]), ("train", ["experiment=nebp_plus", "ckpt_path=/elsewhere/model.ckpt"]),
])
def test_paths_root_moves_every_run_and_sweep(command, overrides, tmp_path):
    cfg = composed(command, [*overrides, f"paths.root={tmp_path}"])
    run_dir, sweep_dir = OmegaConf.select(cfg, "hydra.run.dir"), OmegaConf.select(cfg, "hydra.sweep.dir")
    below = f"{tmp_path}/debug/" if "debug=fdr" in overrides else f"{tmp_path}/"
    assert run_dir.startswith(f"{below}{cfg.task_name}/runs/") and sweep_dir.startswith(f"{below}multiruns/")
    assert "paths.root" not in cfg.hydra.job.override_dirname  # not part of the run's name or label
    assert run_label(cfg.task_name, [*overrides, f"paths.root={tmp_path}"]) == run_label(cfg.task_name, overrides)
    default = composed(command, overrides)
    assert OmegaConf.select(default, "hydra.run.dir").startswith("outputs/")


def _experiment_columns(hparams):
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.plugins.hparams import plugin_data_pb2

    experiment = summaries(hparams)[0]
    assert isinstance(experiment, Summary)
    data = plugin_data_pb2.HParamsPluginData.FromString(experiment.value[0].metadata.plugin_data.content)
    return [info.name for info in data.experiment.hparam_infos], {
        info.name for info in data.experiment.hparam_infos if info.differs}


def test_a_training_run_and_an_eval_run_write_one_hparams_schema(tmp_path):
    train_cfg = composed("train", ["experiment=nebp_plus"])
    train = train_hparams(train_cfg, to_plain(train_cfg.tracker), True, ["experiment=nebp_plus"])
    eval_cfg = composed("eval", ["experiment=bp"])
    evaluated = {**{key: train[key] for key in LEADING}, "features": "none", "task": "bp",
                 **flatten({key: to_plain(eval_cfg[key]) for key in ("tracker", "data", "input_stage")})}
    train_columns, train_leading = _experiment_columns(train)
    eval_columns, eval_leading = _experiment_columns(evaluated)
    assert train_columns == eval_columns == columns(train)
    assert set(train) | set(evaluated) <= set(train_columns)  # every column of either kind of run
    assert train_columns[:len(LEADING)] == list(LEADING) and {"run", "task"} <= set(LEADING)
    assert train_leading == eval_leading == set(LEADING)  # marked differs: TensorBoard lists them first
    assert "model.optimizer.lr" in eval_columns and "tracker.params.gate_sigma" in train_columns


def test_the_hparams_tab_of_an_eval_run_lists_the_training_columns(tmp_path):
    """Through TensorBoard's own reading of the event file (tests/test_eval_cli.py's hparams_table)."""
    from lightning.pytorch.loggers import TensorBoardLogger

    from nebp_lightning.hparams import log_run

    eval_cfg = composed("eval", ["experiment=bp"])
    hparams = {"features": "none", "u": None, "lr": None, "backend": "gaussian", "particles": None, "seed": 0,
               "tags": "bp", "run": "bp", "task": "bp",
               **flatten({key: to_plain(eval_cfg[key]) for key in ("tracker", "data", "input_stage")})}
    logger = TensorBoardLogger(str(tmp_path), name=None, version="", default_hp_metric=False)
    log_run([logger], hparams, {"hp/amota": 0.5})
    logger.finalize("success")
    names, values, _, _ = hparams_table(tmp_path)
    assert names[:len(LEADING)] == list(LEADING) and "model.networks.affinity.features" in names
    assert values["run"] == "bp" and "model.networks.affinity.features" not in values


def test_validation_of_part_of_the_split_says_so(caplog):
    from nebp_lightning.lit.module import NebpPlusModule

    module = SimpleNamespace(trainer=SimpleNamespace(limit_val_batches=1))
    source = SimpleNamespace(scene_tokens=["s0", "s1", "s2", "s3"], split="synth_val")
    with caplog.at_level(logging.WARNING, logger="nebp_lightning.lit.module"):
        NebpPlusModule._warn_untracked_scenes(module, source, ["s0"])
        NebpPlusModule._warn_untracked_scenes(module, source, ["s0", "s1", "s2", "s3"])
    (record,) = caplog.records
    assert record.getMessage() == ("validation tracked 1 of the 4 scenes of split 'synth_val' "
                                   "(trainer.limit_val_batches=1): the objects of the other 3 count as missed, so "
                                   "val/* is not the metric of the split")
