"""Runs beyond one process: a sweep through submitit's local executor (the same launcher plugin as SLURM's),
the SLURM launcher config and DDP over the nodes of a SLURM allocation."""

import json
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from test_eval_cli import ROOT, SMALL_DATA, compose_eval

import nebp_lightning.commands  # noqa: F401  (registers the resolvers of hydra/train.yaml)
from nebp_lightning.cli import CONFIG_DIR, run_eval


def test_a_submitit_sweep_runs_each_job_as_eval_py_would(tmp_path):
    sweep = tmp_path / "sweep"
    env = {**os.environ, "NEBP_DATA_CACHE": os.environ.get("NEBP_DATA_CACHE", str(tmp_path / "cache")),
           "MPLBACKEND": "Agg"}
    common = ["experiment=bp", *SMALL_DATA, "eval.fast=true", "progress=false", "logger=none"]
    proc = subprocess.run([sys.executable, str(ROOT / "eval.py"), "-m", "hydra/launcher=submitit_local",
                           "hydra.launcher.timeout_min=10", *common, "tracker.params.gate_sigma=4.0,6.0",
                           f"hydra.sweep.dir={sweep}"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    jobs = sorted(p for p in sweep.iterdir() if (p / "metrics_summary.json").exists())
    assert [p.name.split("_")[0] for p in jobs] == ["0", "1"], list(sweep.iterdir())
    assert list((sweep / ".submitit").iterdir())  # submitit's job folders: it, not the basic launcher, ran them
    for job, gate in zip(jobs, ["4.0", "6.0"]):
        out = tmp_path / f"direct_{gate}"
        direct = run_eval(compose_eval([*common, f"tracker.params.gate_sigma={gate}"], out), out)
        assert json.loads((job / "metrics_summary.json").read_text())["amota"] == direct["amota"]
        assert (job / "tracking_results.json").read_bytes() == (out / "tracking_results.json").read_bytes()


def composed_train(overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=[f"paths.root_dir={ROOT}", *overrides], return_hydra_config=True)


def test_the_slurm_launcher_config_is_submitits_with_our_defaults():
    cfg = composed_train(["experiment=nebp_plus", "hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                          "hydra.launcher.gpus_per_node=1", "trainer=gpu"])
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert (launcher.partition, launcher.gpus_per_node, launcher.cpus_per_task) == ("gpu", 1, 4)
    assert launcher.max_num_timeout == 2 and cfg.trainer.accelerator == "gpu"


@pytest.mark.parametrize("env, nodes, devices", [({}, 1, 1), ({"SLURM_NNODES": "2", "SLURM_NTASKS_PER_NODE": "4"}, 2, 4)])
def test_ddp_multinode_follows_the_slurm_allocation(env, nodes, devices, monkeypatch):
    for name in ("SLURM_NNODES", "SLURM_NTASKS_PER_NODE"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    trainer = composed_train(["experiment=nebp_plus", "trainer=ddp_multinode"]).trainer
    assert (trainer.num_nodes, trainer.devices) == (nodes, devices)
    assert trainer.strategy._target_ == "lightning.pytorch.strategies.DDPStrategy"
