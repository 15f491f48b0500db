"""Tracking evaluation benchmark: the stock devkit, the devkit with its speed-ups, and the fast evaluator.

On embedded synthetic validation splits of --scenes sizes (4: the default embedded data; larger ones
generated with SyntheticConfig(num_train_scenes=0, num_val_scenes=N), cached), one submission per size from
the greedy baseline (or --tracker bp), each evaluator in a fresh process (fast_2proc: the fast evaluator
with its classes spread over 2 forked processes): wall time of the evaluation call
(NuScenes loading included, imports excluded) and the largest difference of any metric of
metrics_summary.json and metrics_details.json against the stock devkit (or, where the stock devkit was not
run, against the devkit with speed-ups). The stock devkit is quadratic in the number of scenes (its
per-object metrics filter the whole event table per object): --stock-max-scenes and --fixed-max-scenes skip
it above those sizes. Writes bench_eval.json and bench_eval.md into --out; rows of other evaluators from an
earlier invocation with the same --out are kept (e.g. run the slow devkit rows once, the fast ones again).

    python scripts/bench_eval.py --scenes 4 50 150 --out outputs/bench_eval
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

EVALUATORS = ("devkit", "devkit_fixed", "fast", "fast_2proc")


def data_root(scenes: int) -> Path:
    from nebp_lightning.data.synthetic import SyntheticConfig, ensure_dataset

    config = SyntheticConfig() if scenes == 4 else SyntheticConfig(num_train_scenes=0, num_val_scenes=scenes)
    return ensure_dataset(config)


def write_submission(scenes: int, tracker: str, path: Path) -> dict:
    import torch

    from nebp_lightning.data.nuscenes import NuScenesSource
    from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, detections_path
    from nebp_lightning.eval import TrackingSubmission

    torch.set_num_threads(1)
    root = data_root(scenes)
    source = NuScenesSource(root, SyntheticConfig().version, VAL_SPLIT, detections_path(root, VAL_SPLIT))
    submission = TrackingSubmission(source.sample_tokens())
    if tracker == "greedy":
        from nebp_lightning.baselines.greedy import GreedyTracker

        greedy = GreedyTracker()
        for scene in source.scene_tokens:
            greedy.reset()
            for frame in source.frames(scene):
                submission.add(greedy.step(frame))
    else:
        from nebp_lightning.bp.params import ClassParams
        from nebp_lightning.data.classes import TRACKING_CLASSES
        from nebp_lightning.tracking import make_tracker, track_scenes

        bp = make_tracker({"backend": "gaussian"}, {name: ClassParams() for name in TRACKING_CLASSES})
        track_scenes([(s, source.frames(s)) for s in source.scene_tokens], bp, submission, progress=False)
    submission.write(path)
    return {"dataroot": str(root), "version": source.version, "split": VAL_SPLIT,
            "samples": len(source.sample_tokens()), "boxes": submission.num_boxes()}


def run_evaluator(evaluator: str, result: str, dataroot: str, version: str, split: str, out_dir: str
                  ) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and its workers) of one evaluate_tracking call, in a fresh
    process, imports done before the clocks start. CPU time is the figure to compare on a busy machine."""
    import resource

    import warnings

    import nuscenes.eval.tracking.evaluate  # noqa: F401  (import cost is not evaluation cost)
    import sklearn.metrics.pairwise  # noqa: F401

    from nebp_lightning.eval import evaluate_tracking

    warnings.simplefilter("ignore")
    kwargs = {"devkit": {"speedups": False}, "devkit_fixed": {}, "fast": {"fast": True},
              "fast_2proc": {"fast": True, "workers": 2}}[evaluator]
    def cpu() -> float:
        own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime

    start, start_cpu = time.perf_counter(), cpu()
    evaluate_tracking(result, dataroot, version, split, out_dir, **kwargs)
    return time.perf_counter() - start, cpu() - start_cpu


def in_child(fn, *args):
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def max_difference(got: Path, reference: Path) -> tuple[float, str | None]:
    """Largest |difference| over every number of metrics_summary.json and metrics_details.json (NaN == NaN;
    NaN against a number counts as infinite), and where it is."""
    worst: tuple[float, str | None] = (0.0, None)
    for name in ("metrics_summary.json", "metrics_details.json"):
        a, b = _flat(json.loads((got / name).read_text())), _flat(json.loads((reference / name).read_text()))
        for key in set(a) | set(b):
            if key.endswith("eval_time") or key.endswith("evaluator"):
                continue
            x, y = a.get(key), b.get(key)
            if isinstance(x, float) and isinstance(y, float):
                if math.isnan(x) and math.isnan(y):
                    continue
                diff = abs(x - y) if not (math.isnan(x) or math.isnan(y)) else math.inf
            else:
                diff = 0.0 if x == y else math.inf
            if diff > worst[0]:
                worst = (diff, f"{name}:{key}")
    return worst


def _compared(rows: list[dict], scenes: int, run_dir: Path) -> list[dict]:
    """The rows of one size with speed-up and largest difference against the stock devkit (else the devkit
    with speed-ups), the reference being any evaluator of this or an earlier invocation."""
    mine = {row["evaluator"]: row for row in rows if row["scenes"] == scenes}
    reference = next((e for e in ("devkit", "devkit_fixed") if e in mine), None)
    for evaluator, row in mine.items():
        diff, where = (0.0, None) if evaluator == reference or reference is None else \
            max_difference(run_dir / evaluator, run_dir / reference)
        stock = mine.get("devkit", {}).get("seconds")
        row.update(speedup_vs_stock=stock / row["seconds"] if stock else None, reference=reference,
                   max_difference=diff, max_difference_at=where)
    return sorted(rows, key=lambda row: (row["scenes"], EVALUATORS.index(row["evaluator"])))


def _flat(content, prefix=""):
    out = {}
    items = content.items() if isinstance(content, dict) else enumerate(content)
    for key, value in items:
        if isinstance(value, (dict, list)):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) \
                else value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, nargs="+", default=[4, 50, 150])
    parser.add_argument("--tracker", choices=("greedy", "bp"), default="greedy")
    parser.add_argument("--stock-max-scenes", type=int, default=4, help="run the stock devkit up to this size")
    parser.add_argument("--fixed-max-scenes", type=int, default=150, help="the devkit with speed-ups up to this size")
    parser.add_argument("--evaluators", nargs="+", choices=EVALUATORS, default=list(EVALUATORS))
    parser.add_argument("--out", default="outputs/bench_eval")
    args = parser.parse_args()
    os.environ.setdefault("MPLBACKEND", "Agg")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    previous = out / "bench_eval.json"  # rows of earlier invocations (other evaluators) are kept
    rows = json.loads(previous.read_text())["rows"] if previous.is_file() else []
    for scenes in args.scenes:
        result = out / f"{scenes}_scenes" / "tracking_results.json"
        result.parent.mkdir(parents=True, exist_ok=True)
        info = in_child(write_submission, scenes, args.tracker, result)
        limits = {"devkit": args.stock_max_scenes, "devkit_fixed": args.fixed_max_scenes, "fast": scenes,
                  "fast_2proc": scenes}
        seconds = {}
        for evaluator in args.evaluators:
            if scenes > limits[evaluator]:
                continue
            seconds[evaluator] = in_child(run_evaluator, evaluator, str(result), info["dataroot"], info["version"],
                                          info["split"], str(result.parent / evaluator))
            print(f"{scenes} scenes, {evaluator}: {seconds[evaluator][0]:.1f} s ({seconds[evaluator][1]:.1f} s CPU), "
                  f"load average {os.getloadavg()[0]:.1f}", flush=True)
        rows = [row for row in rows if not (row["scenes"] == scenes and row["evaluator"] in seconds)]
        rows += [{"scenes": scenes, "samples": info["samples"], "boxes": info["boxes"], "evaluator": evaluator,
                  "seconds": wall, "cpu_seconds": cpu, "load_average": os.getloadavg()[0]}
                 for evaluator, (wall, cpu) in seconds.items()]
        rows = _compared(rows, scenes, result.parent)
    (out / "bench_eval.json").write_text(json.dumps({"tracker": args.tracker, "rows": rows}, indent=2))
    lines = ["| scenes | samples | boxes | evaluator | wall s | CPU s | speed-up vs stock (wall) "
             "| max metric difference (vs) |", "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        speedup = f"{row['speedup_vs_stock']:.1f}x" if row["speedup_vs_stock"] else "-"
        cpu = f"{row['cpu_seconds']:.1f}" if row.get("cpu_seconds") is not None else "-"
        diff = "reference" if row["evaluator"] == row["reference"] else f"{row['max_difference']:.1e} ({row['reference']})"
        lines.append(f"| {row['scenes']} | {row['samples']} | {row['boxes']} | {row['evaluator']} | "
                     f"{row['seconds']:.1f} | {cpu} | {speedup} | {diff} |")
    (out / "bench_eval.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
