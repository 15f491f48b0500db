"""A non-editable install, as on a cluster: configs inside the package, `nebp-eval` / `nebp-train` console
scripts equal to `python eval.py` / `python train.py`, the embedded data under the working directory."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL_DATA = ["data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1",
              "data.synthetic.num_test_scenes=1", "data.synthetic.scene_seconds=6"]


def run(args, cwd, env, timeout=600):
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The project installed into a fresh directory (no editable link, no index): (site dir, environment)."""
    tmp = tmp_path_factory.mktemp("install")
    source = tmp / "source"  # a copy, so that the build leaves nothing in the checkout
    shutil.copytree(ROOT / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    site = tmp / "site"
    run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
         "--target", str(site), str(source)], tmp, os.environ)
    env = {key: value for key, value in os.environ.items() if key != "NEBP_DATA_CACHE"}
    env.update(PYTHONPATH=str(site), MPLBACKEND="Agg")
    return site, env


@pytest.mark.slow
def test_nebp_eval_of_a_non_editable_install_runs_on_the_embedded_data(installed, tmp_path):
    site, env = installed
    where = run([sys.executable, "-c", "import nebp_lightning; print(nebp_lightning.__file__)"], tmp_path, env)
    assert where.stdout.strip() == str(site / "nebp_lightning" / "__init__.py")  # not the checkout
    assert (site / "hydra_plugins" / "nebp_lightning_sweeper" / "plugins.py").is_file()  # the sweeper's plugin
    run([str(site / "bin" / "nebp-eval"), "experiment=bp", *SMALL_DATA, "eval.fast=true", "progress=false",
         "hydra.run.dir=out"], tmp_path, env)
    summary = json.loads((tmp_path / "out" / "metrics_summary.json").read_text())
    assert 0.5 < summary["amota"] <= 1.0 and summary["evaluator"] == "fast"
    assert (tmp_path / "out" / "eval.log").is_file()
    # without NEBP_DATA_CACHE the embedded data set is generated under the working directory
    (generated,) = (tmp_path / ".cache" / "synthetic").iterdir()
    assert (generated / "detections" / "val.json").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("script,command,overrides", [
    ("train.py", "nebp-train", ["experiment=nebp_plus", "tracker=particle"]),
    ("train.py", "nebp-train", ["experiment=nebp_plus_nobev"]),  # conf/model/networks/clutter/intensity.yaml
    ("eval.py", "nebp-eval", ["experiment=bp", "hparams_search=bp_optuna"]),
])
def test_console_scripts_compose_what_the_repository_scripts_compose(script, command, overrides, installed,
                                                                     tmp_path):
    site, env = installed
    console = run([str(site / "bin" / command), *overrides, "--cfg", "all"], tmp_path, env).stdout
    repository = run([sys.executable, str(ROOT / script), *overrides, "--cfg", "all"], tmp_path,
                     {**os.environ, "MPLBACKEND": "Agg"}).stdout
    assert console == repository and "backend:" in console
