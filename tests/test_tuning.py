"""hparams_search=bp_optuna: a 3-trial Optuna sweep of eval.py on a tiny split writes SWEEP/best_params.yaml,
and tracker.params_file=best_params.yaml reproduces the best trial's AMOTA exactly."""

import json
import os
import subprocess
import sys

import pytest
import yaml
from test_eval_cli import ROOT, SMALL_DATA, compose_eval

from omegaconf import OmegaConf

import nebp_lightning.commands  # noqa: F401  (registers the start_tpe sampler config)
from nebp_lightning.cli import CONFIG_DIR, run_eval
from nebp_lightning.errors import ConfigError
from nebp_lightning.sampler import StartTPESampler


@pytest.mark.slow  # a multirun: two launcher processes import torch and the devkit (~40 s on 2 busy cores)
def test_a_three_trial_sweep_writes_a_parameter_file_that_reproduces_its_best_trial(data_cache, tmp_path):
    sweep = tmp_path / "sweep"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(ROOT / "eval.py"), "-m", "experiment=bp", "hparams_search=bp_optuna",
                           *SMALL_DATA, "data.split=synth_train", "hydra.sweeper.n_trials=3",
                           f"hydra.sweep.dir={sweep}"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    trials = [json.loads(line) for line in (sweep / "trials.jsonl").read_text().splitlines()]
    assert sorted(t["num"] for t in trials) == [0, 1, 2]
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
