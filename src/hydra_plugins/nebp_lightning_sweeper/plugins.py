"""The plugin classes (Hydra finds plugins only under `hydra_plugins`); the work is in nebp_lightning.sweep."""

from __future__ import annotations

import sys
from typing import Any, List, Sequence

from hydra.core.utils import JobReturn
from hydra.plugins.launcher import Launcher
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig


def missing_extra(what: str, extra: str) -> None:
    """End the command with one line naming the extra to install (exit code 2, as for every user error)."""
    sys.stderr.write(f"Error: {what} is not installed: pip install 'nebp-lightning[{extra}]'\n")
    sys.stderr.flush()
    raise SystemExit(2)


class ResumableOptunaSweeper(Sweeper):
    """hydra/sweeper=resumable_optuna (nebp_lightning.sweep.ResumableOptunaSweep)."""

    def __init__(self, **config: Any) -> None:
        try:
            import hydra_plugins.hydra_optuna_sweeper  # noqa: F401
            import optuna  # noqa: F401
        except ImportError:
            missing_extra("the Optuna sweeper of hparams_search (hydra-optuna-sweeper)", "tune")
        from nebp_lightning.sweep import ResumableOptunaSweep

        self.sweeper = ResumableOptunaSweep(**config)

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.sweeper.setup(hydra_context=hydra_context, task_function=task_function, config=config)

    def sweep(self, arguments: List[str]) -> None:
        return self.sweeper.sweep(arguments)


class MissingExtraLauncher(Launcher):
    """Stands in for hydra/launcher=joblib, submitit_local or submitit_slurm while their plugin is missing."""

    def __init__(self, launcher: str, extra: str, **config: Any) -> None:
        missing_extra(f"hydra/launcher={launcher}", extra)

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        raise NotImplementedError

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        raise NotImplementedError
