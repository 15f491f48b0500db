"""The Optuna sweep of `hparams_search` (hydra/sweeper=resumable_optuna): hydra-optuna-sweeper's loop, resumable.

What it adds to hydra-optuna-sweeper 1.3 (whose search-space parsing and trial set-up it reuses):

- resume: with persistent storage (`hydra.sweeper.storage=sqlite:///PATH.db`, `hydra.sweeper.study_name`) the
  study is loaded, the trials a killed sweep left running are marked failed and interrupted (not counted, not
  given to TPE), and only the missing trials run: `hydra.sweeper.n_trials` is the study's total of finished
  trials. With the sampler's per-trial streams (nebp_lightning.sampler) the resumed study proposes the trials
  an uninterrupted one would (with the same hydra.sweeper.n_jobs: trials are told a batch at a time, so a
  kill loses whole batches and the resumed batches fall where the uninterrupted ones did), so it reaches the
  same best trial. One sweep process per study at a time;
- a trial's job number is its Optuna trial number, so the run directories of a resumed sweep (`hydra.sweep.dir`
  given again) do not overwrite the earlier ones;
- after each batch, one line per finished trial (k of N, its objective, the best so far) and SWEEP/trials.jsonl
  rewritten from the study (every finished trial with its run directory, objective, parameters and
  overrides), which the best-trial callbacks (nebp_lightning.tuning) read; SWEEP/optimization_results.yaml
  as hydra-optuna-sweeper writes it.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, List

import optuna
from hydra.utils import instantiate
from hydra_plugins.hydra_optuna_sweeper._impl import OptunaSweeperImpl, create_params_from_overrides
from omegaconf import OmegaConf
from optuna.trial import TrialState

from nebp_lightning.atomic import write_atomic
from nebp_lightning.errors import ConfigError
from nebp_lightning.sampler import INTERRUPTED

log = logging.getLogger(__name__)

TRIALS_FILE = "trials.jsonl"
RUN_DIR = "nebp.run_dir"  # user attributes of a trial
OVERRIDES = "nebp.overrides"


def make_sqlite_dir(storage: Any) -> None:
    """Create the directory of a sqlite storage's file (sqlite:///relative/path.db, sqlite:////absolute/path.db):
    sqlite creates the file but not its directory."""
    if isinstance(storage, str) and storage.startswith("sqlite:///") and storage != "sqlite:///:memory:":
        Path(storage[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)


def mark_interrupted(study: optuna.Study) -> list[int]:
    """Mark the trials a killed sweep left running as failed and interrupted; returns their numbers."""
    numbers = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING)):
        study._storage.set_trial_user_attr(trial._trial_id, INTERRUPTED, True)
        study._storage.set_trial_state(trial._trial_id, TrialState.FAIL)
        numbers.append(trial.number)
    return numbers


def finished_trials(study: optuna.Study) -> list:
    """The trials that count towards n_trials: complete or failed by their own error (not interrupted)."""
    return [t for t in study.get_trials(deepcopy=False)
            if t.state == TrialState.COMPLETE or (t.state == TrialState.FAIL and not t.user_attrs.get(INTERRUPTED))]


def trial_records(study: optuna.Study) -> list[dict[str, Any]]:
    """SWEEP/trials.jsonl's records: every complete trial that knows its run directory, by trial number."""
    return [{"num": t.number, "dir": t.user_attrs[RUN_DIR], "value": float(t.value), "params": dict(t.params),
             "overrides": list(t.user_attrs.get(OVERRIDES, []))}
            for t in sorted(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)), key=lambda t: t.number)
            if RUN_DIR in t.user_attrs]


def best_so_far(study: optuna.Study, maximize: bool):
    complete = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    if not complete:
        return None
    return (max if maximize else min)(sorted(complete, key=lambda t: t.number), key=lambda t: t.value)


class ResumableOptunaSweep(OptunaSweeperImpl):
    """OptunaSweeperImpl with the sweep loop of the module docstring (a single objective only)."""

    def __init__(self, sampler: Any, **config: Any) -> None:
        super().__init__(instantiate(sampler), **config)

    def sweep(self, arguments: List[str]) -> None:
        assert self.config is not None and self.launcher is not None
        if isinstance(self.direction, (list, tuple)) or OmegaConf.is_list(self.direction):
            raise ConfigError("hydra.sweeper.direction: hydra/sweeper=resumable_optuna takes one objective "
                              "(minimize or maximize); use hydra/sweeper=optuna for several")
        if not isinstance(self.sampler, optuna.samplers.BaseSampler):
            raise ConfigError(f"hydra.sweeper.sampler: {type(self.sampler).__name__} is not an Optuna sampler "
                              f"(the grid sampler needs hydra/sweeper=optuna)")
        self._process_searchspace_config()
        params_conf = self._parse_sweeper_params_config()
        params_conf.extend(arguments)
        distributions, fixed_params = create_params_from_overrides(params_conf)
        distributions = {**(self.search_space_distributions or {}), **distributions}
        for name in fixed_params:
            distributions.pop(name, None)
        direction = str(self._get_directions()[0])
        maximize = direction.endswith("maximize")
        make_sqlite_dir(self.storage)
        logging.getLogger("alembic").setLevel(logging.WARNING)  # the RDB storage's schema set-up, line by line
        study = optuna.create_study(study_name=self.study_name, storage=self.storage, sampler=self.sampler,
                                    direction=direction, load_if_exists=True)
        interrupted = mark_interrupted(study)
        done = len(finished_trials(study))
        sweep_dir = Path(self.config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        if done or interrupted:
            log.info("resuming study %r of %s: %d of %d trials finished%s", study.study_name, self.storage, done,
                     self.n_trials, f", trials {interrupted} interrupted (run again)" if interrupted else "")
        while done < self.n_trials:
            trials = [study.ask() for _ in range(min(self.n_trials - done, self.n_jobs))]
            overrides = self._configure_trials(trials, distributions, fixed_params)
            returns = self.launcher.launch(overrides, initial_job_idx=trials[0].number)
            failures = []
            for trial, trial_overrides, ret in zip(trials, overrides, returns):
                trial.set_user_attr(OVERRIDES, list(trial_overrides))
                trial.set_user_attr(RUN_DIR, str(ret.hydra_cfg.hydra.runtime.output_dir))
                try:
                    value = float(ret.return_value)
                    if math.isnan(value):
                        raise ValueError("the objective is NaN")
                except Exception as error:  # the job's error (return_value re-raises it) or a non-number
                    study.tell(trial, state=TrialState.FAIL)
                    failures.append(error)
                    done += 1
                    log.warning("trial %d of %d (number %d) failed: %s", done, self.n_trials, trial.number, error)
                    continue
                study.tell(trial, value)
                done += 1
                best = best_so_far(study, maximize)
                log.info("trial %d of %d (number %d): %.4f, best so far %.4f (trial %d), %s", done, self.n_trials,
                         trial.number, value, best.value, best.number, ret.hydra_cfg.hydra.runtime.output_dir)
            write_atomic(sweep_dir / TRIALS_FILE, "".join(json.dumps(r) + "\n" for r in trial_records(study)))
            if len(failures) / len(returns) > self.max_failure_rate:
                log.error("%d of %d trials of the batch failed (hydra.sweeper.max_failure_rate=%s)", len(failures),
                          len(returns), self.max_failure_rate)
                for ret in returns:
                    ret.return_value  # re-raises the first failed trial's error with its traceback
        write_atomic(sweep_dir / TRIALS_FILE, "".join(json.dumps(r) + "\n" for r in trial_records(study)))
        best = best_so_far(study, maximize)
        if best is None:
            raise RuntimeError(f"study {study.study_name!r}: no trial finished with an objective")
        log.info("best trial %d of study %r: %.4f, %s", best.number, study.study_name, best.value, best.params)
        OmegaConf.save(OmegaConf.create({"name": "optuna", "best_params": best.params, "best_value": best.value}),
                       sweep_dir / "optimization_results.yaml")
