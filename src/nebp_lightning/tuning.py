"""The best trial of a sweep as a parameter file (`hparams_search=bp_optuna`, a Hydra callback).

Every BP run of `eval.py` writes `OUT/tracker_params.yaml` (its effective per-class parameters, input stage
and output policy). In a sweep each finished trial appends its directory and objective to
`SWEEP/trials.jsonl`; when the sweep ends, the trial with the highest objective (the first of equals, as
Optuna's best trial) is copied to `SWEEP/best_params.yaml` with a `tuning` section (data root, split,
AMOTA, trial directory, trials), which `eval.py tracker.params_file=SWEEP/best_params.yaml` reads.

The searches' sampler (`override /hydra/sweeper/sampler: start_tpe`) is TPE whose trial 0 is given
(`hydra.sweeper.sampler.first_trial`: the estimate, factors 1, the configured thresholds and the default
output policy; `nebp_lightning.sampler.StartTPESampler`), so a search starts from the estimated tracker and
its best trial is never below that start on the tuning split.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict

from hydra.core.config_store import ConfigStore
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from hydra_plugins.hydra_optuna_sweeper.config import TPESamplerConfig
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

TRIALS_FILE = "trials.jsonl"
BEST_PARAMS_FILE = "best_params.yaml"


@dataclass
class StartTPESamplerConfig(TPESamplerConfig):
    """The sweeper's TPE config with first_trial (searched key -> value of trial 0)."""

    _target_: str = "nebp_lightning.sampler.StartTPESampler"
    first_trial: Dict[str, Any] = field(default_factory=dict)


ConfigStore.instance().store(group="hydra/sweeper/sampler", name="start_tpe", node=StartTPESamplerConfig,
                             provider="nebp_lightning")


class BestParams(Callback):
    """Hydra callback (hydra.callbacks) that writes SWEEP/best_params.yaml from a sweep of eval.py runs."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / TRIALS_FILE).write_text("")  # this sweep's trials only

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        if config.hydra.mode != RunMode.MULTIRUN:
            return
        try:
            value = float(job_return.return_value)
        except Exception:  # a failed trial (return_value re-raises its error) or a non-numeric objective
            return
        line = json.dumps({"num": int(config.hydra.job.num), "dir": str(config.hydra.runtime.output_dir),
                           "value": value})
        with open(Path(config.hydra.sweep.dir) / TRIALS_FILE, "a") as file:  # one short append per trial
            file.write(line + "\n")

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from nebp_lightning.data.resolve import resolve_data

        paths = resolve_data(OmegaConf.to_container(config.data, resolve=True))
        write_best_params(Path(config.hydra.sweep.dir), str(paths.dataroot), paths.split)


def read_trials(path: Path) -> list[dict[str, Any]]:
    """The trials of a trials.jsonl; a line that is not a trial (a trial killed mid-write) is skipped with a
    warning naming the file and the line, so the finished trials still give best_params.yaml."""
    trials = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            trial = json.loads(line)
            trial = {"num": int(trial["num"]), "dir": str(trial["dir"]), "value": float(trial["value"])}
        except (ValueError, TypeError, KeyError) as error:
            log.warning("%s line %d is not a trial (%s: %s); skipped", path, number, type(error).__name__, error)
            continue
        trials.append(trial)
    return trials


def write_best_params(sweep_dir: Path, dataroot: str, split: str) -> Path:
    """SWEEP/best_params.yaml from SWEEP/trials.jsonl (see the module docstring)."""
    from nebp_lightning.bp.params import load_class_params
    from nebp_lightning.cli import TUNING_KEY
    from nebp_lightning.data.estimate import save_class_params

    trials = [t for t in read_trials(sweep_dir / TRIALS_FILE) if math.isfinite(t["value"])]
    if not trials:
        raise RuntimeError(f"{sweep_dir}: no trial of this sweep finished with a finite objective")
    best = max(sorted(trials, key=lambda t: t["num"]), key=lambda t: t["value"])
    params = load_class_params(Path(best["dir"]) / "tracker_params.yaml")
    params[TUNING_KEY] = {"dataroot": dataroot, "split": split,
                          "amota": best["value"], "trial": best["dir"], "trials": len(trials)}
    path = save_class_params(params, sweep_dir / BEST_PARAMS_FILE,
                             header=f"The best of {len(trials)} trials on split {split!r} (AMOTA {best['value']:.4f}); "
                                    f"report a held-out split")
    log.info("best trial %s (AMOTA %.4f of %d trials): %s", best["dir"], best["value"], len(trials), path)
    return path
