"""Optuna's TPE sampler whose trial 0 is given (hparams_search: the search starts from the estimate), with a
random stream per trial and parameter, so that a resumed study proposes what an uninterrupted one would."""

from __future__ import annotations

import zlib
from typing import Any, Mapping

import numpy as np
import optuna

from nebp_lightning.errors import ConfigError

INTERRUPTED = "nebp.interrupted"  # user attribute of a trial a killed sweep left running (nebp_lightning.sweep)


def trial_index(study, trial) -> int:
    """The trial's place in the study not counting the trials a killed sweep left behind: the same in a resumed
    study as in an uninterrupted one."""
    return sum(1 for t in study.get_trials(deepcopy=False)
               if t.number < trial.number and not t.user_attrs.get(INTERRUPTED))


class StartTPESampler(optuna.samplers.TPESampler):
    """TPE (Optuna) whose first trial takes its values from first_trial (searched key -> value); a searched
    key first_trial lacks is sampled as TPE would. Every other keyword goes to optuna.samplers.TPESampler.

    With a seed, each (trial index, parameter) draws from its own random stream, seeded by (seed, index,
    parameter name), instead of one stream shared in ask order: what a trial proposes depends on the seed,
    its index and the finished trials only, so a study resumed from persistent storage after a kill proposes
    the trials an uninterrupted study would (the interrupted trials are not counted, `trial_index`)."""

    def __init__(self, first_trial: Mapping[str, Any] | None = None, seed: int | None = None, **kwargs: Any) -> None:
        super().__init__(seed=seed, **kwargs)
        self.first_trial = dict(first_trial or {})
        self.seed = seed

    def _reseed(self, index: int, param_name: str) -> None:
        if self.seed is None:
            return
        stream = np.random.RandomState([int(self.seed) & 0xFFFFFFFF, index, zlib.crc32(param_name.encode())])
        self._rng = stream
        self._random_sampler._rng = stream

    def sample_independent(self, study, trial, param_name: str, param_distribution) -> Any:
        index = trial_index(study, trial)
        if index != 0 or param_name not in self.first_trial:
            self._reseed(index, param_name)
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
