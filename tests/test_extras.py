"""The core install without the `tune` and `slurm` extras: every non-sweep command runs, and a sweep or launcher
that needs an extra ends in one line naming it (exit code 2). The core install is this environment with the
extras' packages hidden: a site directory of links to everything else, the interpreter started without its
own site (-S)."""

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL_DATA = ["data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1",
              "data.synthetic.num_test_scenes=1", "data.synthetic.scene_seconds=8",
              "data.synthetic.objects_per_scene=16"]
EXTRAS = ("optuna", "sqlalchemy", "alembic", "hydra_optuna_sweeper", "hydra_joblib_launcher",
          "hydra_submitit_launcher", "submitit")  # the packages only the tune and slurm extras bring


def _hidden(name: str) -> bool:
    """A package or distribution of the extras (`optuna`, `optuna-2.10.1.dist-info`), or a .pth file (the
    editable install's link to src/, which PYTHONPATH gives instead)."""
    return name.lower().split("-")[0] in EXTRAS or name.endswith(".pth")


@pytest.fixture(scope="module")
def core_env(tmp_path_factory):
    """The environment of a subprocess that sees the core install only."""
    site = Path(sysconfig.get_paths()["purelib"])
    shadow = tmp_path_factory.mktemp("core-site")
    for entry in site.iterdir():
        if entry.name == "hydra_plugins":
            (shadow / "hydra_plugins").mkdir()
            for plugin in entry.iterdir():
                if plugin.name not in EXTRAS:
                    (shadow / "hydra_plugins" / plugin.name).symlink_to(plugin)
        elif not _hidden(entry.name):
            (shadow / entry.name).symlink_to(entry)
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": f"{shadow}{os.pathsep}{ROOT / 'src'}"}
    probe = subprocess.run([sys.executable, "-S", "-c", "import optuna"], env=env, capture_output=True, text=True)
    assert probe.returncode != 0 and "No module named 'optuna'" in probe.stderr  # the extras are hidden
    return env


def run(script, args, env, cwd):
    return subprocess.run([sys.executable, "-S", str(ROOT / script), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_eval_runs_without_the_extras(core_env, data_cache, tmp_path):
    proc = run("eval.py", ["experiment=bp", *SMALL_DATA, "eval.fast=true", "progress=false",
                           f"hydra.run.dir={tmp_path / 'run'}"], core_env, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 0.5 < json.loads((tmp_path / "run" / "metrics_summary.json").read_text())["amota"] <= 1.0


@pytest.mark.parametrize("script, args, line", [
    ("eval.py", ["experiment=bp", "hparams_search=bp_optuna"],
     "Error: the Optuna sweeper of hparams_search (hydra-optuna-sweeper) is not installed: "
     "pip install 'nebp-lightning[tune]'"),
    ("train.py", ["hparams_search=nebp_optuna"],
     "Error: the Optuna sweeper of hparams_search (hydra-optuna-sweeper) is not installed: "
     "pip install 'nebp-lightning[tune]'"),
    ("eval.py", ["-m", "hydra/launcher=joblib", "experiment=bp", "seed=0,1"],
     "Error: hydra/launcher=joblib is not installed: pip install 'nebp-lightning[tune]'"),
    ("train.py", ["-m", "hydra/launcher=slurm", "hydra.launcher.partition=gpu", "seed=0,1"],
     "Error: hydra/launcher=submitit_slurm is not installed: pip install 'nebp-lightning[slurm]'"),
    ("eval.py", ["-m", "hydra/launcher=submitit_local", "experiment=bp", "seed=0,1"],
     "Error: hydra/launcher=submitit_local is not installed: pip install 'nebp-lightning[slurm]'"),
])
def test_a_sweep_or_launcher_without_its_extra_is_one_line_naming_it(script, args, line, core_env, tmp_path):
    proc = run(script, [*args, f"hydra.sweep.dir={tmp_path / 'sweep'}"], core_env, tmp_path)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines()[-1] == line, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert not any((tmp_path / "sweep").glob("*/.hydra"))  # no run started
