"""Optuna's TPE sampler whose trial 0 is given (hparams_search: the search starts from the estimate)."""

from __future__ import annotations

from typing import Any, Mapping

import optuna

from nebp_lightning.errors import ConfigError


class StartTPESampler(optuna.samplers.TPESampler):
    """TPE (Optuna) whose trial 0 takes its values from first_trial (searched key -> value); a searched key
    first_trial lacks is sampled as TPE would. Every other keyword goes to optuna.samplers.TPESampler."""

    def __init__(self, first_trial: Mapping[str, Any] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.first_trial = dict(first_trial or {})

    def sample_independent(self, study, trial, param_name: str, param_distribution) -> Any:
        if trial.number != 0 or param_name not in self.first_trial:
            return super().sample_independent(study, trial, param_name, param_distribution)
        value = self.first_trial[param_name]
        try:
            inside = param_distribution._contains(param_distribution.to_internal_repr(value))
        except (ValueError, TypeError):
            inside = False
        if not inside:
            raise ConfigError(f"hydra.sweeper.sampler.first_trial.{param_name}={value!r} is outside its search "
                              f"space {param_distribution}")
        return value
