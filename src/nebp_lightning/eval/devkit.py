"""The official nuScenes tracking evaluation (nuscenes-devkit ``TrackingEval``) behind one function.

``evaluate_tracking(..., fast=True)`` computes the same metrics with ``eval.fast`` instead (same files, a
fraction of the time); the summary's ``"evaluator"`` key says which one wrote it (``"devkit"`` or ``"fast"``).
The devkit itself runs with ``devkit_speedups`` (bit-identical results, several times faster) unless
``speedups=False``.

Sharp edges of devkit 1.2.0 handled here (nuscenes-format.md):
- a submission without any box crashes the devkit: we evaluate a stand-in with one box far outside every
  class range instead, which the devkit filters away, so it computes its own "no prediction" metrics
  (AMOTA 0, AMOTP 2, recall 0) and writes a genuine ``metrics_summary.json``; a warning says so;
- classes absent from the ground truth get NaN in the devkit summary: they are left out of ``per_class``
  of the returned dict (``metrics_summary.json`` itself is left exactly as the devkit wrote it);
- the devkit prints to stdout and draws tqdm bars on stderr: both are silenced unless ``verbose``
  (``progress`` draws a bar of our own over its passes, ``devkit_progress``);
- the devkit's asserts (e.g. a split that does not match the version) become ``DevkitEvaluationError``;
- the devkit ignores ``<dataroot>/<version>/splits.json`` for official split names (``val``, ``train``, ...)
  and then demands the official scenes and a ``*trainval`` version, while the project's loader lets
  ``splits.json`` override them (``data.nuscenes.available_splits``); for such a split we evaluate through a
  scratch data root of symbolic links whose ``splits.json`` holds the same scenes under a custom name.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

from nebp_lightning.atomic import write_atomic
from nebp_lightning.errors import MissingFileError
from nebp_lightning.eval.protocol import DevkitEvaluationError, devkit_config
from nebp_lightning.eval.submission import TrackBox, TrackingSubmission, load_submission

METRIC_NAMES = ("amota", "amotp", "mota", "ids", "recall")

# Far beyond the largest class range (50 m) of tracking_nips_2019 around any ego pose.
_FAR_AWAY = 1.0e6


def evaluate_tracking(
    result_path: str | os.PathLike,
    dataroot: str | os.PathLike,
    version: str,
    split: str,
    output_dir: str | os.PathLike,
    verbose: bool = False,
    fast: bool = False,
    nusc=None,
    speedups: bool = True,
    workers: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """Evaluate a tracking submission with the devkit's ``TrackingEval`` (config ``tracking_nips_2019``).

    Returns ``{"amota", "amotp", "mota", "ids", "recall", "per_class": {class: {same keys}}}``; overall
    values are the devkit's (mean over the classes present in the ground truth, IDS summed), ``per_class``
    holds the classes present in the ground truth. ``output_dir/metrics_summary.json`` is the devkit's
    summary with ``"evaluator": "devkit"`` added (``"fast"`` when ``fast``).

    fast: compute the metrics with ``eval.fast.evaluate_fast`` instead (same files and values; the docstring
    of ``eval.fast.evaluate`` says where rounding may differ). nusc: an opened ``NuScenes`` of dataroot/version for the fast
    evaluator to reuse (the devkit opens its own). speedups: run the devkit within ``devkit_speedups()``.
    workers: the fast evaluator spreads the classes over this many forked processes. progress: a bar over the
    devkit's passes per class and threshold (``devkit_progress``; the fast evaluator takes seconds).

    Cost: the devkit sweeps up to 40 score thresholds per class over the track-mean scores. Rounding box
    scores before evaluation does not shrink that sweep (the means of rounded scores stay distinct): on
    two synthetic scenes (greedy baseline) 3 decimals left AMOTA unchanged (0.9023) and the run time within
    the machine's noise, 2 decimals moved AMOTA by 3e-3; so scores are evaluated as submitted.
    """
    result_path, dataroot, output_dir = Path(result_path), Path(dataroot), Path(output_dir)
    if not result_path.is_file():
        raise MissingFileError(f"tracking submission {result_path} does not exist")
    if not (dataroot / version).is_dir():
        raise MissingFileError(f"nuScenes tables {dataroot / version} (dataroot/version) do not exist")
    output_dir.mkdir(parents=True, exist_ok=True)
    if fast:
        from nebp_lightning.eval.fast import evaluate_fast

        return summarize(evaluate_fast(result_path, dataroot, version, split, output_dir, nusc=nusc, verbose=verbose,
                                       workers=workers))

    with tempfile.TemporaryDirectory(prefix="nebp_eval_") as scratch:
        evaluated = result_path
        submission = load_submission(result_path)  # validates it with clear messages before the devkit does
        if submission.num_boxes() == 0:
            warnings.warn(
                f"{result_path} holds no box at all (the devkit crashes on that): reporting the devkit's "
                "metrics for no predictions (AMOTA 0)",
                stacklevel=2,
            )
            evaluated = _write_stand_in(submission, Path(scratch) / "no_box_stand_in.json")
        devkit_root, devkit_split = _custom_split_root(dataroot, version, split, Path(scratch) / "dataroot")
        where = f"submission {result_path}, split {split!r} of {dataroot / version}"
        devkit_out = Path(scratch) / "devkit_output"  # the devkit writes its files in place: moved atomically
        summary = _run_devkit(evaluated, devkit_root, version, devkit_split, devkit_out, verbose, where, speedups,
                              progress)
        written = json.loads((devkit_out / "metrics_summary.json").read_text())
        written["evaluator"] = "devkit"
        write_atomic(output_dir / "metrics_details.json", (devkit_out / "metrics_details.json").read_bytes())
        write_atomic(output_dir / "metrics_summary.json", json.dumps(written, indent=2))
    summary["evaluator"] = "devkit"
    return summarize(summary)


def summarize(summary: dict[str, Any]) -> dict[str, Any]:
    """The flat metrics dict of a devkit ``metrics_summary.json`` content (see ``evaluate_tracking``)."""
    result: dict[str, Any] = {name: _metric_value(name, summary[name]) for name in METRIC_NAMES}
    label_metrics = summary["label_metrics"]
    result["per_class"] = {
        name: {metric: _metric_value(metric, label_metrics[metric][name]) for metric in METRIC_NAMES}
        for name in sorted(label_metrics["amota"])
        if not math.isnan(label_metrics["amota"][name])
    }
    return result


def _metric_value(name: str, value: float) -> float | int:
    return int(value) if name == "ids" and not math.isnan(value) else float(value)


def _write_stand_in(submission: TrackingSubmission, path: Path) -> Path:
    """The submission plus one box far from every ego pose: the devkit filters it out by distance."""
    if not submission.results:
        raise DevkitEvaluationError("the submission lists no sample token at all")
    first_token = next(iter(submission.results))
    submission.add(
        [
            TrackBox(
                sample_token=first_token,
                translation=(_FAR_AWAY, _FAR_AWAY, 0.0),
                size=(1.0, 1.0, 1.0),
                rotation=(1.0, 0.0, 0.0, 0.0),
                velocity=(0.0, 0.0),
                tracking_id="no-box-stand-in",
                tracking_name="car",
                tracking_score=0.0,
            )
        ]
    )
    return submission.write(path)


def _custom_split_root(dataroot: Path, version: str, split: str, scratch: Path) -> tuple[Path, str]:
    """(data root, split name) under which the devkit evaluates the scenes ``splits.json`` gives ``split``."""
    from nuscenes.utils.splits import is_predefined_split

    custom = dataroot / version / "splits.json"
    if not (is_predefined_split(split) and custom.is_file()):
        return dataroot, split
    with custom.open() as file:
        splits = json.load(file)
    if not isinstance(splits, dict) or split not in splits:
        return dataroot, split
    alias = f"custom_{split}"
    while alias in splits or is_predefined_split(alias):
        alias = f"custom_{alias}"
    (scratch / version).mkdir(parents=True)
    for entry in dataroot.iterdir():
        if entry.name != version:
            (scratch / entry.name).symlink_to(entry.resolve())
    for entry in (dataroot / version).iterdir():
        if entry.name != "splits.json":
            (scratch / version / entry.name).symlink_to(entry.resolve())
    (scratch / version / "splits.json").write_text(json.dumps({**splits, alias: splits[split]}))
    return scratch, alias


def _run_devkit(
    result_path: Path, dataroot: Path, version: str, split: str, output_dir: Path, verbose: bool, where: str,
    speedups: bool = True, progress: bool = False,
) -> dict[str, Any]:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nuscenes.eval.tracking.evaluate import TrackingEval

    from nebp_lightning.eval.devkit_progress import devkit_progress
    from nebp_lightning.eval.devkit_speedups import devkit_speedups

    config = devkit_config()
    quiet = contextlib.nullcontext() if verbose else _silenced()
    faster = devkit_speedups() if speedups else contextlib.nullcontext()
    try:
        with devkit_progress(len(config.class_names), progress), quiet, faster:
            evaluation = TrackingEval(
                config=config,
                result_path=str(result_path),
                eval_set=split,
                output_dir=str(output_dir),
                nusc_version=version,
                nusc_dataroot=str(dataroot),
                verbose=verbose,
            )
            return evaluation.main(render_curves=False)
    except AssertionError as error:
        raise DevkitEvaluationError(f"nuscenes-devkit rejected {where}: {error}") from error
    except KeyError as error:
        raise DevkitEvaluationError(
            f"nuscenes-devkit could not find {error} for {where}: a sample token of the split missing from the "
            "submission, or a missing table entry (e.g. a sample without a LIDAR_TOP key frame)"
        ) from error
    except Exception as error:
        if "Invalid box type: None" in str(error):
            raise DevkitEvaluationError(
                f"{where}: no ground-truth box (with lidar or radar points) in the split; metrics are undefined"
            ) from error
        raise


@contextlib.contextmanager
def _silenced():
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        yield
