"""hparams_search=bp_optuna: a 3-trial Optuna sweep of eval.py on a tiny split (no -m: the search config sets
hydra.mode) writes SWEEP/best_params.yaml, and tracker.params_file=best_params.yaml reproduces the best trial's
AMOTA exactly; a sweep with sqlite storage killed after some trials resumes and reaches the same trials and best
trial as an uninterrupted one; nebp_optuna names the best run and its checkpoint."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from test_eval_cli import ROOT, SMALL_DATA, compose_eval

from omegaconf import OmegaConf

import nebp_lightning.commands
from nebp_lightning.cli import CONFIG_DIR, run_eval
from nebp_lightning.errors import ConfigError
from nebp_lightning.sampler import StartTPESampler


@pytest.mark.slow  # a multirun: two launcher processes import torch and the devkit (~40 s on 2 busy cores)
def test_a_three_trial_sweep_writes_a_parameter_file_that_reproduces_its_best_trial(data_cache, tmp_path):
    sweep = tmp_path / "sweep"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(ROOT / "eval.py"), "experiment=bp", "hparams_search=bp_optuna",
                           *SMALL_DATA, "data.split=synth_train", "hydra.sweeper.n_trials=3",
                           f"hydra.sweep.dir={sweep}"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    trials = [json.loads(line) for line in (sweep / "trials.jsonl").read_text().splitlines()]
    assert sorted(t["num"] for t in trials) == [0, 1, 2]
    progress = re.findall(r"trial (\d) of 3 \(number (\d)\): (0\.\d{4}), best so far (0\.\d{4}) \(trial (\d)\)",
                          proc.stdout + proc.stderr)
    assert [k for k, *_ in progress] == ["1", "2", "3"]  # one line per finished trial
    values = {t["num"]: t["value"] for t in trials}
    for k, number, value, best, best_number in progress:
        so_far = {n: v for n, v in values.items() if n <= int(number)}
        assert float(value) == pytest.approx(values[int(number)], abs=5e-5)
        assert float(best) == pytest.approx(max(so_far.values()), abs=5e-5) and so_far[int(best_number)] == max(
            so_far.values())
    assert len({t["value"] for t in trials}) > 1  # the trials differ: the overrides reached the tracker
    first = yaml.safe_load((tmp_path / next(t["dir"] for t in trials if t["num"] == 0) / ".hydra/overrides.yaml")
                           .read_text())
    assert {"tracker.scale.survival_prob=1.0", "tracker.params.gate_sigma=5.0",
            "tracker.output_policy.combine=arithmetic", "tracker.output_policy.max_missed=8"} <= set(first)  # the estimate
    best = yaml.safe_load((sweep / "best_params.yaml").read_text())
    optuna_best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())["best_value"]
    assert best["tuning"]["amota"] == max(t["value"] for t in trials) == optuna_best
    assert best["tuning"]["split"] == "synth_train" and best["tuning"]["trials"] == 3
    assert set(best["output_policy"]) == {"submit_threshold", "combine", "existence_weight", "missed_decay",
                                          "max_missed"}

    out = tmp_path / "reproduce"
    cfg = compose_eval(["experiment=bp", *SMALL_DATA, "data.split=synth_train", "eval.fast=true", "progress=false",
                        f"tracker.params_file={sweep / 'best_params.yaml'}"], out)
    metrics = run_eval(cfg, out)
    assert metrics["amota"] == best["tuning"]["amota"]  # exactly: the same boxes, the same scores
    trial_dir = next(t["dir"] for t in trials if t["value"] == best["tuning"]["amota"])
    assert (out / "tracking_results.json").read_bytes() == (tmp_path / trial_dir / "tracking_results.json").read_bytes()


@pytest.mark.parametrize("config, search", [("eval", "bp_optuna"), ("eval", "bp_policy"), ("train", "nebp_optuna")])
def test_every_searched_key_is_a_key_of_the_composed_config(config, search, tmp_path):
    """A sweeper override of a key the config lacks fails every trial: each searched key must exist."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    overrides = [f"hparams_search={search}", f"paths.output_dir={tmp_path}", f"paths.root_dir={ROOT}"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config, overrides=[*(["experiment=bp"] if config == "eval" else []), *overrides],
                      return_hydra_config=True)
    searched = list(cfg.hydra.sweeper.params)
    assert len(searched) >= 3
    missing = object()
    assert [key for key in searched if OmegaConf.select(cfg, key, default=missing) is missing] == []
    assert cfg.hydra.sweeper.direction == "maximize" and cfg.hydra.launcher.n_jobs == 2


def test_a_broken_trials_line_is_skipped_with_a_warning_naming_it(tmp_path, caplog):
    from nebp_lightning.data.estimate import save_class_params
    from nebp_lightning.tuning import write_best_params

    for num, amota in ((0, 0.5), (1, 0.7)):
        trial = tmp_path / str(num)
        trial.mkdir()
        save_class_params({"car": {"survival": 0.9 + num / 100}}, trial / "tracker_params.yaml")
    lines = [json.dumps({"num": 0, "dir": str(tmp_path / "0"), "value": 0.5}),
             '{"num": 2, "dir": "/killed/mid-wri',  # a trial killed while appending
             json.dumps({"num": 3, "value": 0.9}),  # no directory
             json.dumps({"num": 1, "dir": str(tmp_path / "1"), "value": 0.7}), ""]
    (tmp_path / "trials.jsonl").write_text("\n".join(lines))
    with caplog.at_level("WARNING"):
        path = write_best_params(tmp_path, "/data", "synth_train")
    best = yaml.safe_load(path.read_text())
    assert best["tuning"]["trial"] == str(tmp_path / "1") and best["tuning"]["trials"] == 2
    assert best["car"]["survival"] == pytest.approx(0.91)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("trials.jsonl line 2" in w for w in warnings) and any("line 3" in w and "dir" in w for w in warnings)


@pytest.mark.parametrize("config, search", [("eval", "bp_optuna"), ("eval", "bp_policy"), ("train", "nebp_optuna")])
def test_trial_0_of_a_search_is_the_configured_tracker(config, search, tmp_path):
    """The sampler's first trial is the estimate and the defaults: every searched key, at the composed value
    (the output policy at OutputPolicy's defaults), inside its search space; trials 1.. are TPE's."""
    import optuna
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from hydra_plugins.hydra_optuna_sweeper._impl import create_optuna_distribution_from_override
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from nebp_lightning.eval.output_policy import OutputPolicy

    overrides = [f"hparams_search={search}", f"paths.output_dir={tmp_path}", f"paths.root_dir={ROOT}"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config, overrides=[*(["experiment=bp"] if config == "eval" else []), *overrides],
                      return_hydra_config=True)
    sampler = instantiate(cfg.hydra.sweeper.sampler)
    parser = OverridesParser.create()
    space = {key: create_optuna_distribution_from_override(parser.parse_override(f"{key}={value}"))
             for key, value in cfg.hydra.sweeper.params.items()}
    space = {key: d for key, d in space.items() if isinstance(d, optuna.distributions.BaseDistribution)}  # fixed
    study = optuna.create_study(sampler=sampler, direction="maximize")
    first, second = study.ask(space), study.ask(space)
    assert set(first.params) == set(space)
    default_policy = OutputPolicy()
    for key, value in first.params.items():
        group, name = key.rsplit(".", 1)
        expected = getattr(default_policy, name) if group == "tracker.output_policy" else OmegaConf.select(cfg, key)
        if key == "tracker.output_policy.max_missed":
            expected = 8  # the range's top for the default's "no limit"
        elif group == "tracker.scale":
            expected = 1.0  # the estimate itself
        assert value == expected, key
    assert first.params != second.params

    sampler = StartTPESampler(first_trial={"tracker.params.gate_sigma": 20.0}, seed=0)
    with pytest.raises(ConfigError, match=r"first_trial.tracker.params.gate_sigma=20.0 is outside"):
        optuna.create_study(sampler=sampler).ask({"tracker.params.gate_sigma": optuna.distributions.UniformDistribution(3.0, 8.0)})


def sweep_in_process(script, argv, monkeypatch):
    """`python eval.py|train.py ARGV` in this process (the imports and the data already loaded: a few seconds),
    the root logger restored afterwards (Hydra configures it for its jobs)."""
    import logging

    handlers, level = logging.root.handlers[:], logging.root.level
    monkeypatch.setattr(sys, "argv", [script, *argv])
    try:
        (nebp_lightning.commands.evaluate if script == "eval.py" else nebp_lightning.commands.train)()
    finally:
        logging.root.handlers[:], logging.root.level = handlers, level


RESUMABLE = ["experiment=bp", "hparams_search=bp_optuna", *SMALL_DATA, "data.split=synth_train",
             "hydra.sweeper.sampler.n_startup_trials=2",  # trials 2 and 3 are TPE's, from trials 0 and 1
             "hydra.launcher.n_jobs=1"]  # the trials in this process; still asked two at a time (hydra.sweeper.n_jobs)


def test_a_killed_sweep_with_sqlite_storage_resumes_to_the_trials_and_best_trial_of_an_uninterrupted_one(
        data_cache, tmp_path, monkeypatch, capsys):
    import optuna

    from nebp_lightning.sampler import INTERRUPTED
    from nebp_lightning.tuning import read_trials

    def sweep(name, n_trials):
        sweep_in_process("eval.py", [*RESUMABLE, f"hydra.sweeper.n_trials={n_trials}",
                                     f"hydra.sweep.dir={tmp_path / name}",
                                     f"hydra.sweeper.storage=sqlite:///{tmp_path / name / 'study.db'}"], monkeypatch)
        return read_trials(tmp_path / name / "trials.jsonl")

    whole = sweep("whole", 4)
    sweep("killed", 2)
    # killed in its second batch: both trials asked (running in the storage), neither told
    storage = f"sqlite:///{tmp_path / 'killed' / 'study.db'}"
    study = optuna.load_study(study_name="bp", storage=storage)
    for _ in range(2):
        study.ask().suggest_float("tracker.params.gate_sigma", 3.0, 8.0)
    capsys.readouterr()
    resumed = sweep("killed", 4)
    printed = capsys.readouterr()
    assert "resuming study 'bp' of " in printed.out + printed.err
    assert "2 of 4 trials finished, trials [2, 3] interrupted (run again)" in printed.out + printed.err
    assert [t["num"] for t in whole] == [0, 1, 2, 3] and [t["num"] for t in resumed] == [0, 1, 4, 5]
    assert [(t["params"], t["value"]) for t in resumed] == [(t["params"], t["value"]) for t in whole]
    assert len({t["value"] for t in whole}) > 1  # the trials differ
    states = {t.number: (t.state.name, t.user_attrs.get(INTERRUPTED)) for t in
              optuna.load_study(study_name="bp", storage=storage).trials}
    assert states == {0: ("COMPLETE", None), 1: ("COMPLETE", None), 2: ("FAIL", True), 3: ("FAIL", True),
                      4: ("COMPLETE", None), 5: ("COMPLETE", None)}
    best_whole, best_resumed = (yaml.safe_load((tmp_path / name / "best_params.yaml").read_text())
                                for name in ("whole", "killed"))
    trial_whole, trial_resumed = best_whole["tuning"].pop("trial"), best_resumed["tuning"].pop("trial")
    assert best_resumed == best_whole and best_whole["tuning"]["trials"] == 4
    index = [t["dir"] for t in whole].index(trial_whole)
    assert trial_resumed == resumed[index]["dir"]  # the same trial of the study, under its number there
    # the run directories of both invocations are kept side by side (job number = trial number)
    assert sorted(p.name.split("_")[0] for p in (tmp_path / "killed").iterdir() if p.is_dir()) == ["0", "1", "4", "5"]


def test_the_sampler_proposes_by_trial_index_not_by_ask_order():
    """A study resumed after interrupted trials proposes what an uninterrupted one proposes at the same index."""
    import optuna

    from nebp_lightning.sweep import mark_interrupted

    space = {"x": optuna.distributions.UniformDistribution(0.0, 1.0),
             "n": optuna.distributions.IntUniformDistribution(0, 8)}

    def run(interrupt_after):
        study = optuna.create_study(sampler=StartTPESampler(seed=3, n_startup_trials=2), direction="maximize")
        proposed = []
        while len(proposed) < 5:
            if len(proposed) == interrupt_after:
                study.ask(space)  # left running, as by a kill
                mark_interrupted(study)
                interrupt_after = None
            trial = study.ask(space)
            proposed.append(trial.params)
            study.tell(trial, trial.params["x"] - trial.params["n"] / 10)
        return proposed

    uninterrupted = run(None)
    assert len({p["x"] for p in uninterrupted}) == 5
    assert run(3) == uninterrupted


def test_a_training_sweep_names_the_best_run_and_its_checkpoint(tmp_path):
    from nebp_lightning.tuning import write_best_training

    lines = []
    for num, amota in ((0, 0.61), (1, 0.74), (2, 0.74), (3, float("nan"))):
        run = tmp_path / f"{num}_nebp_plus"
        (run / "checkpoints").mkdir(parents=True)
        checkpoint = run / "checkpoints" / "epoch_003.ckpt"
        (run / "selected_checkpoint.json").write_text(json.dumps({"checkpoint": str(checkpoint), "score": amota}))
        (run / "test").mkdir()
        (run / "test" / "metrics_summary.json").write_text(json.dumps({"amota": 0.5 + num / 100}))
        lines.append(json.dumps({"num": num, "dir": str(run), "value": amota, "params": {"model.loss.u": num / 10},
                                 "overrides": [f"model.loss.u={num / 10}", "experiment=nebp_plus",
                                               "hparams_search=nebp_optuna", "hydra.sweeper.n_trials=4"]}))
    (tmp_path / "trials.jsonl").write_text("\n".join(lines) + "\n")
    best = yaml.safe_load(write_best_training(tmp_path, "synth_val").read_text())
    # trial 1: the first of the best two
    assert best["params"] == {"model.loss.u": 0.1}
    assert best["overrides"] == ["model.loss.u=0.1", "experiment=nebp_plus"]  # a training run, not a sweep
    assert best["tuning"] == {"split": "synth_val", "amota": 0.74, "trial": str(tmp_path / "1_nebp_plus"),
                              "checkpoint": str(tmp_path / "1_nebp_plus" / "checkpoints" / "epoch_003.ckpt"),
                              "test_amota": 0.51, "trials": 3}


@pytest.mark.parametrize("config, search", [("eval", "bp_optuna"), ("eval", "bp_policy"), ("train", "nebp_optuna"),
                                            ("train", "loss_u")])
def test_every_search_is_a_multirun_and_the_optuna_ones_write_their_best_trial(config, search, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.types import RunMode

    overrides = [f"hparams_search={search}", f"paths.output_dir={tmp_path}", f"paths.root_dir={ROOT}"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config, overrides=[*(["experiment=bp"] if config == "eval" else []), *overrides],
                      return_hydra_config=True)
    assert cfg.hydra.mode == RunMode.MULTIRUN  # `eval.py hparams_search=...` sweeps without -m
    if search != "loss_u":
        assert cfg.hydra.sweeper._target_.endswith("ResumableOptunaSweeper")
        callback = {"eval": "nebp_lightning.tuning.BestParams", "train": "nebp_lightning.tuning.BestTraining"}[config]
        assert [c._target_ for c in cfg.hydra.callbacks.values()] == [callback]
