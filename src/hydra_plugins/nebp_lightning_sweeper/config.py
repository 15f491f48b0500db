"""Configs of nebp-lightning's Hydra plugins, free of optional imports: every command composes without the
`tune` and `slurm` extras (the plugins say what to install when a sweep or launcher needs them).

- hydra/sweeper=resumable_optuna: the Optuna sweeper's keys (hydra-optuna-sweeper 1.3), resumable from
  persistent storage (nebp_lightning.sweep);
- hydra/sweeper/sampler=start_tpe: TPE whose first trial is given (nebp_lightning.sampler);
- hydra/launcher=joblib, submitit_local, submitit_slurm when their plugin is not installed: a launcher that
  ends the command with the `pip install` line (the plugin's own config wins when it is installed).
"""

# no `from __future__ import annotations`: Hydra's plugin scan runs this module before it is in sys.modules,
# where dataclasses look string annotations up
import importlib.util
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

PLUGIN = "hydra_plugins.nebp_lightning_sweeper.plugins"


@dataclass
class StartTPESamplerConf:
    """optuna.samplers.TPESampler's keys (hydra-optuna-sweeper's TPESamplerConfig) and first_trial."""

    _target_: str = "nebp_lightning.sampler.StartTPESampler"
    seed: Optional[int] = None
    consider_prior: bool = True
    prior_weight: float = 1.0
    consider_magic_clip: bool = True
    consider_endpoints: bool = False
    n_startup_trials: int = 10
    n_ei_candidates: int = 24
    multivariate: bool = False
    warn_independent_sampling: bool = True
    first_trial: Dict[str, Any] = field(default_factory=dict)  # searched key -> value of the first trial


@dataclass
class ResumableOptunaSweeperConf:
    """hydra-optuna-sweeper's OptunaSweeperConf; n_trials counts the study's finished trials, those of earlier
    runs on the same storage and study_name included."""

    _target_: str = f"{PLUGIN}.ResumableOptunaSweeper"
    _recursive_: bool = False  # the sampler is built after the check that Optuna is installed
    defaults: List[Any] = field(default_factory=lambda: [{"sampler": "start_tpe"}])
    sampler: Any = MISSING
    direction: Any = "minimize"
    storage: Optional[Any] = None  # e.g. sqlite:///sweep.db: the study persists and a killed sweep resumes
    study_name: Optional[str] = None
    n_trials: int = 20
    n_jobs: int = 2  # trials asked per batch
    max_failure_rate: float = 0.0
    search_space: Optional[Dict[str, Any]] = None
    params: Optional[Dict[str, str]] = None
    custom_search_space: Optional[str] = None


store = ConfigStore.instance()
store.store(group="hydra/sweeper", name="resumable_optuna", node=ResumableOptunaSweeperConf,
            provider="nebp_lightning")
store.store(group="hydra/sweeper/sampler", name="start_tpe", node=StartTPESamplerConf, provider="nebp_lightning")

# Launchers of the extras, as stand-ins while their plugin is missing. The keys our configs set are declared so
# that composition gets as far as the launcher, which then names the extra.
_MISSING_LAUNCHERS = {
    "hydra_plugins.hydra_joblib_launcher": ("tune", {"joblib": ["n_jobs", "backend", "prefer", "timeout"]}),
    "hydra_plugins.hydra_submitit_launcher": ("slurm", {
        name: ["submitit_folder", "timeout_min", "cpus_per_task", "gpus_per_node", "tasks_per_node", "mem_gb",
               "nodes", "name", "partition", "qos", "comment", "constraint", "exclude", "gres", "cpus_per_gpu",
               "gpus_per_task", "mem_per_gpu", "mem_per_cpu", "account", "signal_delay_s", "max_num_timeout",
               "additional_parameters", "array_parallelism", "setup", "srun_args"]
        for name in ("submitit_local", "submitit_slurm")}),
}
for _module, (_extra, _launchers) in _MISSING_LAUNCHERS.items():
    if importlib.util.find_spec(_module) is None:
        for _name, _keys in _launchers.items():
            store.store(group="hydra/launcher", name=_name, provider="nebp_lightning",
                        node={"_target_": f"{PLUGIN}.MissingExtraLauncher", "launcher": _name, "extra": _extra,
                              **{key: None for key in _keys}})
