"""The best trial of a sweep as a file (`hparams_search`: Hydra callbacks after the sweep).

The sweeper (hydra/sweeper=resumable_optuna, nebp_lightning.sweep) keeps `SWEEP/trials.jsonl`: every finished
trial of the study (those of earlier runs on the same storage included) with its run directory, objective,
parameters and overrides. When the sweep ends:

- `BestParams` (hparams_search=bp_optuna, bp_policy: eval.py runs): every BP run writes `OUT/tracker_params.yaml`
  (its effective per-class parameters, input stage and output policy); the best trial's is copied to
  `SWEEP/best_params.yaml` with a `tuning` section (data root, split, AMOTA, trial directory, trials), which
  `eval.py tracker.params_file=SWEEP/best_params.yaml` reads;
- `BestTraining` (hparams_search=nebp_optuna: train.py runs): `SWEEP/best_params.yaml` with the best trial's
  searched values and overrides and a `tuning` section (validation split, AMOTA, run directory, the selected
  checkpoint, its held-out AMOTA when the run has one, trials): `eval.py experiment=... ckpt_path=CHECKPOINT`
  evaluates it.

The best trial is the one with the highest objective, the first of equals (as Optuna's best trial).
The searches' sampler (`override /hydra/sweeper/sampler: start_tpe`) is TPE whose trial 0 is given
(`hydra.sweeper.sampler.first_trial`: the estimate, factors 1, the configured thresholds and the default
output policy; `nebp_lightning.sampler.StartTPESampler`), so a search starts from the estimated tracker and
its best trial is never below that start on the tuning split.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from nebp_lightning.atomic import write_atomic

log = logging.getLogger(__name__)

TRIALS_FILE = "trials.jsonl"  # written by nebp_lightning.sweep
BEST_PARAMS_FILE = "best_params.yaml"


class BestParams(Callback):
    """Hydra callback (hydra.callbacks) that writes SWEEP/best_params.yaml from a sweep of eval.py runs."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from nebp_lightning.data.resolve import resolve_data

        paths = resolve_data(OmegaConf.to_container(config.data, resolve=True))
        write_best_params(Path(config.hydra.sweep.dir), str(paths.dataroot), paths.split)


class BestTraining(Callback):
    """Hydra callback (hydra.callbacks) that writes SWEEP/best_params.yaml from a sweep of train.py runs."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        write_best_training(Path(config.hydra.sweep.dir), str(config.data.split))


def read_trials(path: Path) -> list[dict[str, Any]]:
    """The trials of a trials.jsonl; a line that is not a trial (a trial killed mid-write) is skipped with a
    warning naming the file and the line, so the finished trials still give best_params.yaml."""
    trials = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            trial = json.loads(line)
            trial = {**trial, "num": int(trial["num"]), "dir": str(trial["dir"]), "value": float(trial["value"])}
        except (ValueError, TypeError, KeyError) as error:
            log.warning("%s line %d is not a trial (%s: %s); skipped", path, number, type(error).__name__, error)
            continue
        trials.append(trial)
    return trials


def best_trial(sweep_dir: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(the finished trials with a finite objective, the best of them) of SWEEP/trials.jsonl."""
    trials = [t for t in read_trials(sweep_dir / TRIALS_FILE) if math.isfinite(t["value"])]
    if not trials:
        raise RuntimeError(f"{sweep_dir}: no trial of this sweep finished with a finite objective")
    return trials, max(sorted(trials, key=lambda t: t["num"]), key=lambda t: t["value"])


def write_best_params(sweep_dir: Path, dataroot: str, split: str) -> Path:
    """SWEEP/best_params.yaml from SWEEP/trials.jsonl (see the module docstring)."""
    from nebp_lightning.bp.params import load_class_params
    from nebp_lightning.cli import TUNING_KEY
    from nebp_lightning.data.estimate import save_class_params

    trials, best = best_trial(sweep_dir)
    params = load_class_params(Path(best["dir"]) / "tracker_params.yaml")
    params[TUNING_KEY] = {"dataroot": dataroot, "split": split,
                          "amota": best["value"], "trial": best["dir"], "trials": len(trials)}
    path = save_class_params(params, sweep_dir / BEST_PARAMS_FILE,
                             header=f"The best of {len(trials)} trials on split {split!r} (AMOTA {best['value']:.4f}); "
                                    f"report a held-out split")
    log.info("best trial %s (AMOTA %.4f of %d trials): %s", best["dir"], best["value"], len(trials), path)
    return path


def write_best_training(sweep_dir: Path, split: str) -> Path:
    """SWEEP/best_params.yaml of a sweep of train.py runs (see the module docstring)."""
    import yaml

    from nebp_lightning.cli import SELECTED_CHECKPOINT_FILE

    trials, best = best_trial(sweep_dir)
    run = Path(best["dir"])
    selection = run / SELECTED_CHECKPOINT_FILE
    checkpoint = json.loads(selection.read_text()).get("checkpoint") if selection.is_file() else None
    test_summary = run / "test" / "metrics_summary.json"
    test_amota = float(json.loads(test_summary.read_text())["amota"]) if test_summary.is_file() else None
    # the overrides that train the best trial's run again (not a sweep: no hparams_search, no hydra.*)
    overrides = [o for o in best.get("overrides", [])
                 if not o.split("=")[0].lstrip("+~").startswith(("hparams_search", "hydra"))]
    content = {"params": best.get("params", {}), "overrides": overrides,
               "tuning": {"split": split, "amota": best["value"], "trial": str(run), "checkpoint": checkpoint,
                          "test_amota": test_amota, "trials": len(trials)}}
    header = (f"# The best of {len(trials)} training trials on validation split {split!r} "
              f"(AMOTA {best['value']:.4f}):\n"
              f"#   eval.py experiment=<the sweep's> ckpt_path={checkpoint} data.split=<a held-out split>\n"
              f"# tuning.test_amota is its held-out figure: compare trials on validation only\n")
    path = write_atomic(sweep_dir / BEST_PARAMS_FILE, header + yaml.safe_dump(content, sort_keys=False))
    log.info("best trial %s (validation AMOTA %.4f of %d trials), checkpoint %s: %s", run, best["value"], len(trials),
             checkpoint, path)
    return path
