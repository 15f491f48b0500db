"""Installs, as on a cluster and as in development: the repository's top-level conf/ shipped inside the wheel as
nebp_lightning.conf, the `nebp-eval` / `nebp-train` console scripts equal to `python eval.py` / `python train.py`,
an editable install reading the checkout's conf/ and finding the sweeper plugin, the embedded data under the
working directory. The wheel is built offline (no index, no build isolation)."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import yaml

from nebp_lightning.configs import config_dir

ROOT = Path(__file__).resolve().parents[1]
SMALL_DATA = ["data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1",
              "data.synthetic.num_test_scenes=1", "data.synthetic.scene_seconds=6"]
OFFLINE = ["-q", "--no-deps", "--no-build-isolation", "--no-index"]  # pip options: no index, no downloads


def run(args, cwd, env, timeout=600):
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def test_the_package_list_of_pyproject_holds_every_package_of_src():
    """pyproject.toml lists the packages (a package-dir mapping rules out `find`): a package added to src/ and
    not to the list would be missing from every install."""
    tomllib = pytest.importorskip("tomllib")
    from setuptools import find_namespace_packages

    setuptools_config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = find_namespace_packages(str(ROOT / "src"), exclude=["*__pycache__", "*__pycache__.*"])
    assert "hydra_plugins.nebp_lightning_sweeper" in found and "nebp_lightning.eval.fast" in found
    assert set(setuptools_config["packages"]) == {*found, "nebp_lightning.conf"}
    assert setuptools_config["package-dir"] == {"": "src", "nebp_lightning.conf": "conf"}


def test_the_configs_are_found_in_an_install_and_in_a_checkout(tmp_path):
    assert config_dir(ROOT / "src" / "nebp_lightning") == ROOT / "conf"  # a checkout: src/nebp_lightning has none
    installed = tmp_path / "site" / "nebp_lightning"
    (installed / "conf").mkdir(parents=True)
    (installed / "conf" / "train.yaml").write_text("task_name: train\n")
    assert config_dir(installed) == installed / "conf"
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "train.yaml").write_text("task_name: train\n")
    assert config_dir(installed) == installed / "conf"  # the package's own configs first
    with pytest.raises(FileNotFoundError, match="no Hydra configs"):
        config_dir(tmp_path / "site" / "elsewhere" / "nebp_lightning")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A copy of the checkout's packaging inputs, so that a build leaves nothing in the checkout."""
    copy = tmp_path_factory.mktemp("source")
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("src", "conf"):
        shutil.copytree(ROOT / name, copy / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, copy / name)
    return copy


@pytest.fixture(scope="module")
def wheel(source, tmp_path_factory):
    dist = tmp_path_factory.mktemp("dist")
    run([sys.executable, "-m", "pip", "wheel", *OFFLINE, "-w", str(dist), str(source)], dist, os.environ)
    (built,) = dist.glob("nebp_lightning-*.whl")
    return built


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory):
    """The wheel installed into a fresh directory (no editable link, no index): (site dir, environment)."""
    site = tmp_path_factory.mktemp("install") / "site"
    run([sys.executable, "-m", "pip", "install", *OFFLINE, "--target", str(site), str(wheel)], site.parent, os.environ)
    env = {key: value for key, value in os.environ.items() if key != "NEBP_DATA_CACHE"}
    env.update(PYTHONPATH=str(site), MPLBACKEND="Agg")
    return site, env


@pytest.mark.slow
def test_the_wheel_ships_every_config_of_conf_inside_the_package(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    configs = {f"nebp_lightning/conf/{path.relative_to(ROOT / 'conf').as_posix()}"
               for path in (ROOT / "conf").rglob("*.yaml")}
    assert len(configs) > 40 and "nebp_lightning/conf/train.yaml" in configs
    assert configs | {"nebp_lightning/conf/__init__.py"} <= names
    assert not [name for name in names if name.split("/")[0] in ("conf", "user_conf")]  # nothing at the top level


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


def main_config_source(printed: str) -> tuple[dict, str]:
    """`--cfg all` output without hydra.runtime.config_sources, and the path of its main config source."""
    cfg = yaml.safe_load(printed)
    sources = cfg["hydra"]["runtime"].pop("config_sources")
    (main,) = [source["path"] for source in sources if source["provider"] == "main"]
    return cfg, main


@pytest.mark.slow
@pytest.mark.parametrize("script,command,overrides", [
    ("train.py", "nebp-train", ["experiment=nebp_plus", "tracker=particle"]),
    ("train.py", "nebp-train", ["experiment=nebp_plus_nobev"]),  # conf/model/networks/clutter/intensity.yaml
    ("eval.py", "nebp-eval", ["experiment=bp", "hparams_search=bp_optuna"]),
])
def test_console_scripts_compose_what_the_repository_scripts_compose(script, command, overrides, installed,
                                                                     tmp_path):
    site, env = installed
    console, console_configs = main_config_source(
        run([str(site / "bin" / command), *overrides, "--cfg", "all"], tmp_path, env).stdout)
    repository, repository_configs = main_config_source(
        run([sys.executable, str(ROOT / script), *overrides, "--cfg", "all"], tmp_path,
            {**os.environ, "MPLBACKEND": "Agg"}).stdout)
    assert console == repository and "backend" in console["tracker"]
    assert (console_configs, repository_configs) == (str(site / "nebp_lightning" / "conf"), str(ROOT / "conf"))


@pytest.mark.slow
def test_an_editable_install_reads_the_checkouts_conf_and_finds_the_sweeper_plugin(source, tmp_path):
    """setuptools' default editable mode serves the conf/ mapping through an import hook; the Hydra sweeper
    plugin under src/hydra_plugins must still be on the namespace's path, where Hydra's plugin scan looks."""
    site = tmp_path / "editable"
    run([sys.executable, "-m", "pip", "install", *OFFLINE, "--target", str(site), "-e", str(source)], tmp_path,
        os.environ)
    # the interpreter without its own site (whose .pth files may link another checkout), the editable site added
    # before the interpreter's site-packages: an editable install of the running checkout there holds a finder
    # module of the same name, which must not shadow this install's
    purelib = sysconfig.get_paths()["purelib"]
    probe = (f"import site, sys; site.addsitedir({str(site)!r}); sys.path.append({purelib!r})\n"
             "import nebp_lightning.configs\n"
             "from hydra.core.plugins import Plugins\n"
             "from hydra.plugins.sweeper import Sweeper\n"
             "print(nebp_lightning.configs.config_dir())\n"
             "print(' '.join(p.__name__ for p in Plugins.instance().discover(Sweeper)))\n")
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    found_dir, sweepers = run([sys.executable, "-S", "-c", probe], tmp_path, env).stdout.splitlines()
    assert found_dir == str(source / "conf")
    assert "ResumableOptunaSweeper" in sweepers.split()
