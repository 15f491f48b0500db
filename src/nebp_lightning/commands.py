"""The command lines: `nebp-train` (= `python train.py`) and `nebp-eval` (= `python eval.py`).

Both read the Hydra configs of the package (`nebp_lightning.configs.config_dir`: the checkout's conf/, shipped
inside an installed package), so they run from any directory; user configs come from `user_conf/` of the working
directory and run directories go to `outputs/` under it (`paths.root`).
"""

import functools
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
# hydra.searchpath holds the working directory's user_conf/ (user_conf/local/default.yaml): optional, so no warning
warnings.filterwarnings("ignore", message="provider=hydra.searchpath in main, path=user_conf is not available")

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from nebp_lightning.configs import config_dir  # noqa: E402
from nebp_lightning.errors import exit_on_user_error  # noqa: E402
from nebp_lightning.logs import lightning_messages_once  # noqa: E402

CONFIG_PATH = str(config_dir())  # an absolute path: Hydra reads it as is


def resume_run_dir(ckpt_path: str | None, new_run_dir: str) -> str:
    """hydra.run.dir (conf/hydra/train.yaml): RUN for a checkpoint RUN/checkpoints/*.ckpt of a Hydra run,
    else new_run_dir."""
    if ckpt_path:
        checkpoints = Path(os.path.abspath(ckpt_path)).parent
        if checkpoints.name == "checkpoints" and (checkpoints.parent / ".hydra").is_dir():
            return str(checkpoints.parent)
    return new_run_dir


def name_suffix(override_dirname: str) -> str:
    """hydra.run.dir / hydra.sweep.subdir (conf/hydra/default.yaml): `_` and the overrides, or nothing."""
    from nebp_lightning.hparams import directory_name

    return f"_{directory_name(override_dirname)}" if override_dirname else ""


def _command_line(config_name: str):
    """main (a @hydra.main function of `config_name`) reading the command line: the config it composes checked
    first (`preflight.check_command_line`: one line and exit code 2 for a bad value, an unknown key or a
    composition error, before Hydra writes the run directory)."""

    def wrap(main):
        @functools.wraps(main)
        def run(*args, **kwargs):
            if not args and not kwargs:
                from nebp_lightning.preflight import check_command_line

                check_command_line(config_name, sys.argv[1:])
            return main(*args, **kwargs)

        return run

    return wrap


OmegaConf.register_new_resolver("resume_run_dir", resume_run_dir, replace=True)
OmegaConf.register_new_resolver("name_suffix", name_suffix, replace=True)


@_command_line("train")
@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="train")
@exit_on_user_error  # bad data, config or checkpoint: its message and exit code 2, no traceback
def train(cfg: DictConfig) -> float:
    """Train NEBP+ (or an ablation) and validate it with the official nuscenes-devkit evaluation.

        nebp-train experiment=nebp_plus
        nebp-train -m experiment=nebp_plus model.loss.u=0.1,0.5,1.0
        nebp-train experiment=nebp_plus data=nuscenes data.dataroot=DIR data.version=VERSION \\
            data.train_split=SPLIT data.train_detections=DETECTIONS.json data.split=SPLIT data.detections=DETECTIONS.json
    """
    from nebp_lightning.cli import run_train
    from nebp_lightning.schema import check_config

    check_config(cfg, "train")  # a sweep's drawn values (the command line was checked before the run)
    lightning_messages_once()
    hydra_cfg = HydraConfig.get()
    metrics = run_train(cfg, Path(hydra_cfg.runtime.output_dir), list(hydra_cfg.overrides.task))
    return float(metrics["amota"])


@_command_line("eval")
@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="eval")
@exit_on_user_error  # bad data, config or checkpoint: its message and exit code 2, no traceback
def evaluate(cfg: DictConfig) -> float:
    """Track a split with the BP tracker (or a trained NEBP+ model) and evaluate it with the nuscenes-devkit.

        nebp-eval experiment=bp
        nebp-eval experiment=bp data=nuscenes data.dataroot=DIR data.version=VERSION data.split=SPLIT \\
            data.detections=DETECTIONS.json [data.train_split=SPLIT data.train_detections=DETECTIONS.json]
        nebp-eval experiment=nebp_plus ckpt_path=CKPT
    """
    from nebp_lightning.cli import run_eval
    from nebp_lightning.schema import check_config

    check_config(cfg, "eval")  # a sweep's drawn values (the command line was checked before the run)
    if cfg.get("ckpt_path"):  # a checkpoint loads Lightning (BP alone imports it only to log at the end)
        lightning_messages_once()
    hydra_cfg = HydraConfig.get()
    metrics = run_eval(cfg, Path(hydra_cfg.runtime.output_dir), list(hydra_cfg.overrides.task))
    return float(metrics.get("amota", "nan"))  # nan: eval.evaluate=false, nothing evaluated
