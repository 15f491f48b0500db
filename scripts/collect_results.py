"""Collect run directories into one Markdown table: one row per experiment and setting, the mean and standard
deviation over its seeds, and the paired difference to BP.

    python scripts/collect_results.py outputs/*/runs/* outputs/multiruns/*/*              # held-out test split
    python scripts/collect_results.py --split val outputs/*/runs/* outputs/multiruns/*/*  # validation split
    python scripts/collect_results.py --classes outputs/*/runs/* outputs/multiruns/*/*     # with each class's AMOTA
    python scripts/collect_results.py --plot amota.png outputs/*/runs/* outputs/multiruns/*/*  # and as a figure

A run directory holds `.hydra/config.yaml`, `.hydra/overrides.yaml` and its metrics. A training run: the
validation split's `metrics_summary.json` (data.split, where its checkpoint was selected) and the held-out
split's `test/metrics_summary.json` (data.test_split). An eval.py run: `metrics_summary.json` of data.split,
which is the test split when data.split is data.test_split (`eval.py experiment=bp data.split=synth_test`)
and the validation split otherwise. Runs without metrics of the chosen split are listed on stderr.

Rows: runs grouped by their label (`nebp_lightning.hparams.run_label`, the `run` column of TensorBoard's
HPARAMS tab): the task (the experiment's task_name) and the command-line overrides other than the seed and
the ones that do not change what is measured (ckpt_path, data.split, hydra.*, progress), comma-separated as
in the run directory's name, e.g. `nebp_plus model.loss.u=0.1,tracker=particle`. Per row: n seeds,
AMOTA mean +- standard deviation (n - 1 in the denominator), mean AMOTP, IDS and recall, and dAMOTA: the
per-seed differences to the BP run (task `--baseline`, default bp) of the same split, seed and tracker
configuration, their mean +- standard deviation and the 95 % t interval of the mean. When the baseline has
one run only for that split and tracker (the Gaussian BP tracker does not depend on the seed), it pairs with
every seed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from nebp_lightning.hparams import flatten, run_label



@dataclass(frozen=True)
class Run:
    """One run directory's metrics on one split."""

    path: str
    task: str
    label: str  # the row: task and overrides but the seed and the split (hparams.run_label, TensorBoard's `run`)
    seed: int
    split: str
    tracker: str  # the tracker config, as canonical JSON (pairs a row with its BP run)
    amota: float
    amotp: float
    ids: float
    recall: float
    minutes: float
    class_amota: dict[str, float] = field(default_factory=dict)  # the devkit's per-class AMOTA (label_metrics)


def load_run(run: Path, split: str) -> Run | None:
    """The run's metrics on its `split` ("test": the held-out split, "val": the validation split), or None."""
    hydra_dir = run / ".hydra"
    config = yaml.safe_load((hydra_dir / "config.yaml").read_text()) if (hydra_dir / "config.yaml").is_file() else {}
    overrides = (yaml.safe_load((hydra_dir / "overrides.yaml").read_text()) or []) \
        if (hydra_dir / "overrides.yaml").is_file() else []
    data = config.get("data") or {}
    evaluated, test_split = data.get("split"), data.get("test_split")
    if (run / "test" / "metrics_summary.json").is_file():  # a training run: val at OUT, test at OUT/test
        summary_path = run / ("test" if split == "test" else "") / "metrics_summary.json"
        split_name = test_split if split == "test" else evaluated
    else:  # an eval.py run (or a training run without a test split): data.split at OUT
        is_test = test_split is not None and evaluated == test_split
        summary_path = run / "metrics_summary.json" if is_test == (split == "test") else None
        split_name = evaluated
    if summary_path is None or not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text())
    files = [p.stat().st_mtime for p in run.rglob("*") if p.is_file()]
    task = config.get("task_name", run.name)
    return Run(path=str(run), task=task, label=run_label(task, overrides),
               seed=int(config.get("seed", 0)), split=str(split_name),
               tracker=json.dumps(config.get("tracker"), sort_keys=True), amota=float(summary["amota"]),
               amotp=float(summary["amotp"]), ids=float(summary["ids"]), recall=float(summary["recall"]),
               minutes=(max(files) - min(files)) / 60.0 if files else 0.0,
               class_amota={name: float(value) for name, value in
                            ((summary.get("label_metrics") or {}).get("amota") or {}).items() if value is not None})


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1 in the denominator; NaN for one value)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, math.nan
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))


def t_half_width(std: float, n: int, level: float = 0.95) -> float:
    """Half width of the two-sided t interval of a mean of n values with sample standard deviation std."""
    if n < 2:
        return math.nan
    from scipy.stats import t

    return float(t.ppf(0.5 + level / 2.0, n - 1)) * std / math.sqrt(n)


def same_tracker(a: str, b: str) -> bool:
    """Whether two runs' tracker configs (canonical JSON) are the same tracker: the same backend, and every
    key both configs set (not null) with the same value. A key only one of them sets (a key added to the
    configs between the two runs, or one the backend ignores and a later config version leaves null) does not
    separate them."""
    flat_a, flat_b = flatten(json.loads(a) or {}), flatten(json.loads(b) or {})  # null values read "null"
    if flat_a.get("backend") in (None, "null") or flat_a.get("backend") != flat_b.get("backend"):
        return a == b
    shared = [key for key in flat_a.keys() & flat_b.keys() if "null" not in (flat_a[key], flat_b[key])]
    return all(flat_a[key] == flat_b[key] for key in shared)


def paired_differences(runs: list[Run], baseline: list[Run]) -> list[float]:
    """AMOTA of each run minus that of its baseline run (same split and tracker, `same_tracker`; same seed, or
    the single baseline run of that split and tracker). Runs without a baseline are left out."""
    out = []
    for run in runs:
        candidates = [b for b in baseline if b.split == run.split and same_tracker(b.tracker, run.tracker)]
        same_seed = [b for b in candidates if b.seed == run.seed]
        match = same_seed or (candidates if len(candidates) == 1 else [])
        if match:
            out.append(run.amota - match[0].amota)
    return out


@dataclass
class Row:
    label: str
    split: str
    seeds: list[int]
    amota: tuple[float, float]
    amotp: float
    ids: float
    recall: float
    minutes: float
    delta: list[float]  # paired AMOTA differences to the baseline
    class_amota: dict[str, float] = field(default_factory=dict)  # per class, the mean over the row's runs


def table_rows(runs: list[Run], baseline_task: str = "bp") -> list[Row]:
    groups: dict[tuple, list[Run]] = {}
    for run in runs:
        groups.setdefault((run.task, run.label, run.split), []).append(run)
    baseline = [r for r in runs if r.task == baseline_task]
    rows = []
    for (task, label, split), members in groups.items():
        members = sorted(members, key=lambda r: r.seed)
        delta = [] if task == baseline_task else paired_differences(members, baseline)
        rows.append(Row(label=label, split=split, seeds=[r.seed for r in members],
                        amota=mean_std([r.amota for r in members]),
                        amotp=mean_std([r.amotp for r in members])[0], ids=mean_std([r.ids for r in members])[0],
                        recall=mean_std([r.recall for r in members])[0],
                        minutes=mean_std([r.minutes for r in members])[0], delta=delta,
                        class_amota=_class_means(members)))
    return sorted(rows, key=lambda r: (r.label != baseline_task, r.label, r.split))


def _class_means(members: list[Run]) -> dict[str, float]:
    """Per class, the mean AMOTA over the runs that report the class."""
    names = sorted({name for run in members for name in run.class_amota})
    return {name: mean_std([r.class_amota[name] for r in members if name in r.class_amota])[0] for name in names}


def _pm(mean: float, std: float, sign: bool = False) -> str:
    value = f"{mean:+.4f}" if sign else f"{mean:.4f}"
    return value if math.isnan(std) else f"{value} +- {std:.4f}"


def format_delta(delta: list[float]) -> str:
    if not delta:
        return "-"
    mean, std = mean_std(delta)
    half = t_half_width(std, len(delta))
    interval = "" if math.isnan(half) else f" [{mean - half:+.4f}, {mean + half:+.4f}]"
    return f"{_pm(mean, std, sign=True)}{interval} (n={len(delta)})"


def format_table(rows: list[Row], times: bool = False, classes: bool = False) -> str:
    """The Markdown table; times adds the minutes column, classes one AMOTA column per class (the mean over the
    row's seeds; "-" where a row's runs do not report the class)."""
    names = sorted({name for row in rows for name in row.class_amota}) if classes else []
    head = ("| row | split | seeds | AMOTA | dAMOTA to BP [95 % CI] | AMOTP | IDS | recall |" + (" minutes |" if times else "")
            + "".join(f" {name} |" for name in names))
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        line = (f"| {row.label} | {row.split} | {','.join(map(str, row.seeds))} | {_pm(*row.amota)} | "
                f"{format_delta(row.delta)} | {row.amotp:.3f} | {row.ids:.1f} | {row.recall:.3f} |")
        line += f" {row.minutes:.1f} |" if times else ""
        line += "".join(f" {row.class_amota[n]:.3f} |" if n in row.class_amota else " - |" for n in names)
        lines.append(line)
    return "\n".join(lines)


def plot_class_amota(rows: list[Row], path: Path):
    """Per-class AMOTA of the rows side by side (a group of bars per class, one bar per row; the overall AMOTA
    first, with the spread over seeds where a row has several), written to `path`; returns the figure."""
    import os

    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt

    names = sorted({name for row in rows for name in row.class_amota})
    groups = ["overall", *names]
    splits = len({row.split for row in rows}) > 1
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.0 + len(groups) * (0.5 + 0.25 * len(rows))), 4.5), dpi=100)
    cmap = plt.get_cmap("tab10")
    for k, row in enumerate(rows):
        values = [row.amota[0], *(row.class_amota.get(name, math.nan) for name in names)]
        errors = [row.amota[1]] + [math.nan] * len(names)  # NaN: no error bar
        positions = [g - 0.4 + width * (k + 0.5) for g in range(len(groups))]
        ax.bar(positions, values, width, yerr=errors, capsize=2, color=cmap(k % 10),
               label=f"{row.label} ({row.split})" if splits else row.label)
    ax.set_xticks(range(len(groups)), groups, rotation=30, ha="right")
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("AMOTA")
    ax.set_title(f"AMOTA per class ({', '.join(sorted({row.split for row in rows}))})")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return fig


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--split", choices=("test", "val"), default="test",
                        help="the held-out test split (default) or the validation split (checkpoint selection)")
    parser.add_argument("--baseline", default="bp", help="task name of the baseline runs (default: bp)")
    parser.add_argument("--times", action="store_true", help="add the mean wall time of a row's runs (file times)")
    parser.add_argument("--classes", action="store_true",
                        help="add each class's AMOTA (mean over seeds): on a small split a row's difference to BP "
                             "can sit in the few tracks of one rare class")
    parser.add_argument("--plot", type=Path, default=None, metavar="PNG",
                        help="also draw each row's per-class AMOTA side by side into PNG")
    args = parser.parse_args(argv)
    runs, skipped = [], []
    for path in args.runs:
        run = load_run(path, args.split)
        (runs.append(run) if run is not None else skipped.append(str(path)))
    if skipped:
        print(f"no {args.split} metrics in: {' '.join(skipped)}", file=sys.stderr)
    if not runs:
        raise SystemExit(f"no run directory with metrics of the {args.split} split among the arguments")
    rows = table_rows(runs, args.baseline)
    table = format_table(rows, args.times, args.classes)
    print(table)
    if args.plot is not None:
        import matplotlib.pyplot as plt

        plt.close(plot_class_amota(rows, args.plot))
        print(f"per-class AMOTA of {len(rows)} rows: {args.plot}")
    return table


if __name__ == "__main__":
    main()
