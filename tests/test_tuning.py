"""hparams_search=bp_optuna: a 3-trial Optuna sweep of eval.py on a tiny split writes SWEEP/best_params.yaml,
and tracker.params_file=best_params.yaml reproduces the best trial's AMOTA exactly."""

import json
import os
import subprocess
import sys

import pytest
import yaml
from test_eval_cli import ROOT, SMALL_DATA, compose_eval

from nebp_lightning.cli import CONFIG_DIR, run_eval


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


@pytest.mark.parametrize("config, search", [("eval", "bp_optuna"), ("train", "nebp_optuna")])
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
