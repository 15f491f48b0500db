"""Collect run directories into one Markdown table: one row per experiment and setting, the mean and standard
deviation over its seeds, and the paired difference to BP.

    python scripts/collect_results.py outputs/*/runs/* outputs/multiruns/*/*              # held-out test split
    python scripts/collect_results.py --split val outputs/*/runs/* outputs/multiruns/*/*  # validation split
    python scripts/collect_results.py --classes outputs/*/runs/* outputs/multiruns/*/*     # with each class's AMOTA
    python scripts/collect_results.py --plot amota.png outputs/*/runs/* outputs/multiruns/*/*  # and as a figure
    python scripts/collect_results.py --markdown docs/results.md README.md --table table2-gaussian RUNS...

--markdown FILE... --table NAME writes the paper's Table II (its rows in the paper's order, each seed's AMOTA,
the 95 % intervals, the run time, the commands that made the runs) into the region of each FILE between
`<!-- table:NAME -->` and `<!-- /table -->`; the rest of each file stays byte for byte.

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
every seed. An eval.py run of a checkpoint (ckpt_path) counts with the seed and the tracker it ran with
(`checkpoint_settings.json`: the checkpoint's, where its command line did not set them).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from nebp_lightning.atomic import write_atomic
from nebp_lightning.errors import MissingFileError, UserError
from nebp_lightning.hparams import flatten, run_label

# eval.py with ckpt_path writes it (tasks/checkpoint_settings.SETTINGS_FILE, not imported: that module loads torch)
SETTINGS_FILE = "checkpoint_settings.json"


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
    script: str = "train"  # the config the run composed: train (train.py) or eval (eval.py)
    overrides: tuple[str, ...] = ()  # its command line (.hydra/overrides.yaml)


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
    # eval.py with ckpt_path: the seed and tracker it ran with, the checkpoint's where the command line left them
    settings_file = run / SETTINGS_FILE
    settings = json.loads(settings_file.read_text()) if settings_file.is_file() else {}
    seed = settings.get("seed", config.get("seed", 0))
    tracker = settings["tracker"] if "tracker" in settings else resolved_tracker(config)
    return Run(path=str(run), task=task, label=run_label(task, overrides),
               seed=int(seed), split=str(split_name),
               tracker=json.dumps(tracker, sort_keys=True), amota=float(summary["amota"]),
               amotp=float(summary["amotp"]), ids=float(summary["ids"]), recall=float(summary["recall"]),
               minutes=(max(files) - min(files)) / 60.0 if files else 0.0,
               class_amota={name: float(value) for name, value in
                            ((summary.get("label_metrics") or {}).get("amota") or {}).items() if value is not None},
               script=run_script(run), overrides=tuple(map(str, overrides)))


def resolved_tracker(config: dict):
    """The tracker config of .hydra/config.yaml with its interpolations resolved (Hydra saves them as written,
    `${data.roi_half_width}`; checkpoint_settings.json holds values); as written where one does not resolve."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        return OmegaConf.to_container(OmegaConf.create(config).get("tracker"), resolve=True)
    except (OmegaConfBaseException, ValueError):
        return config.get("tracker")


def run_script(run: Path) -> str:
    """`train` or `eval`: the config Hydra composed (.hydra/hydra.yaml's hydra.job.config_name); without that
    file, a run with checkpoints or test metrics is a training run."""
    hydra_file = run / ".hydra" / "hydra.yaml"
    if hydra_file.is_file():
        name = ((yaml.safe_load(hydra_file.read_text()) or {}).get("hydra") or {}).get("job", {}).get("config_name")
        if name in ("train", "eval"):
            return name
    return "train" if (run / "checkpoints").is_dir() or (run / "test" / "metrics_summary.json").is_file() else "eval"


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
    minutes: float  # the mean over the row's runs
    delta: list[float]  # paired AMOTA differences to the baseline
    class_amota: dict[str, float] = field(default_factory=dict)  # per class, the mean over the row's runs
    task: str = ""
    seed_amota: list[float] = field(default_factory=list)  # in the order of seeds
    total_minutes: float = 0.0  # the sum over the row's runs
    command: str = ""  # the command line that makes the row's runs (`row_command`)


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
                        class_amota=_class_means(members), task=task, seed_amota=[r.amota for r in members],
                        total_minutes=sum(r.minutes for r in members), command=row_command(members)))
    return sorted(rows, key=lambda r: (r.label != baseline_task, r.label, r.split))


def row_command(members: list[Run]) -> str:
    """The command line of a row's runs as typed: the script, the first run's overrides but the seed and
    hydra.*, and the seeds (`-m ... seed=0,1,2` for several), each argument shell-quoted where it needs it."""
    def key(override: str) -> str:
        return override.split("=", 1)[0].lstrip("+~")

    first = members[0]
    kept = [o for o in first.overrides if key(o) != "seed" and not key(o).startswith("hydra.")]
    seeded = any(key(o) == "seed" for run in members for o in run.overrides)
    if seeded:
        kept.append(f"seed={','.join(str(r.seed) for r in members)}")
    multirun = ["-m"] if len(members) > 1 else []
    return " ".join(["python", f"{first.script}.py", *multirun, *map(shlex.quote, kept)])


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
    head = ("| row | split | seeds | AMOTA | dAMOTA to BP [95 % CI] | AMOTP | IDS | recall |"
            + (" minutes |" if times else "") + "".join(f" {name} |" for name in names))
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        line = (f"| {row.label} | {row.split} | {','.join(map(str, row.seeds))} | {_pm(*row.amota)} | "
                f"{format_delta(row.delta)} | {row.amotp:.3f} | {row.ids:.1f} | {row.recall:.3f} |")
        line += f" {row.minutes:.1f} |" if times else ""
        line += "".join(f" {row.class_amota[n]:.3f} |" if n in row.class_amota else " - |" for n in names)
        lines.append(line)
    return "\n".join(lines)


# The paper's Table II: (task, row name) in the paper's order; rows of other tasks follow, named by their task.
TABLE_II_ROWS = (
    ("bp", "BP"),
    ("nebp", "NEBP"),
    ("ablation_affinity_motion_bp", "NEBP+, only affinity, motion and BP features"),
    ("ablation_affinity_shape_bp", "NEBP+, only affinity, shape (and heat) and BP features"),
    ("ablation_affinity_only", "NEBP+, only affinity"),
    ("ablation_false_alarm_only", "NEBP+, only false-alarm rejection"),
    ("nebp_plus_heldout", "NEBP+"),
    ("nebp_plus", "NEBP+"),
)
REGION_END = "<!-- /table -->"


class MarkdownRegionError(UserError):
    """A Markdown file lacks the marker comments of the region to write."""


def table_ii_rows(rows: list[Row]) -> list[tuple[str, Row]]:
    """(row name, row) in the paper's order, the rows of other tasks after them; within a task, by label."""
    order = {task: k for k, (task, _) in enumerate(TABLE_II_ROWS)}
    names = dict(TABLE_II_ROWS)
    ranked = sorted(rows, key=lambda r: (order.get(r.task, len(order)), r.label, r.split))
    return [(names.get(row.task, row.task), row) for row in ranked]


def mean_interval(values: list[float], sign: bool = False) -> str:
    """`mean [low, high]`: the mean and its 95 % t interval (the mean alone for one value)."""
    mean, std = mean_std(values)
    half = t_half_width(std, len(values))
    spec = "+.4f" if sign else ".4f"
    text = format(mean, spec)
    return text if math.isnan(half) else f"{text} [{format(mean - half, spec)}, {format(mean + half, spec)}]"


def format_table_ii(rows: list[Row], commands: list[str] | None = None) -> str:
    """The Table II region: the table, a line saying what its columns are, and the commands that make its
    runs (`commands`, else each row's `row_command`)."""
    head = ("| row | run | seeds | AMOTA per seed | AMOTA [95 % CI] | vs BP [95 % CI] | AMOTP | IDS | recall "
            "| wall-hours |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, row in table_ii_rows(rows):
        delta = "-" if not row.delta else mean_interval(row.delta, sign=True) + (
            f" (n={len(row.delta)})" if len(row.delta) != len(row.seeds) else "")
        lines.append(f"| {name} | `{row.label}` | {','.join(map(str, row.seeds))} | "
                     f"{', '.join(f'{a:.4f}' for a in row.seed_amota)} | {mean_interval(row.seed_amota)} | {delta} | "
                     f"{row.amotp:.3f} | {row.ids:.1f} | {row.recall:.3f} | {row.total_minutes / 60.0:.2f} |")
    splits = ", ".join(f"`{split}`" for split in sorted({row.split for row in rows}))
    legend = (f"Split {splits}; written by `scripts/collect_results.py --markdown` from the run directories. AMOTA "
              "and its difference to BP (paired: the same split, seed and tracker settings): the mean over seeds "
              "and its 95 % t interval. AMOTP, IDS, recall: means over seeds. wall-hours: the sum over the row's "
              "runs of each run's wall time (the span of its run directory's file times).")
    if commands is None:
        commands = list(dict.fromkeys(row.command for _, row in table_ii_rows(rows)))
    return "\n".join([*lines, "", legend, "", "```bash", *commands, "```"])


def replace_region(text: str, name: str, content: str, path: str) -> str:
    """`text` with the lines between `<!-- table:NAME -->` and the next `<!-- /table -->` replaced by content."""
    start = f"<!-- table:{name} -->"
    found = text.count(start)
    if found != 1:
        problem = f"no marker `{start}`" if found == 0 else f"the marker `{start}` occurs {found} times"
        raise MarkdownRegionError(f"{path}: {problem} (the region to write lies between `{start}` and "
                                  f"`{REGION_END}`, each once in the file)")
    head, rest = text.split(start, 1)
    if REGION_END not in rest:
        raise MarkdownRegionError(f"{path}: no `{REGION_END}` after the marker `{start}`")
    tail = rest[rest.index(REGION_END):]
    body = content.rstrip("\n")
    return f"{head}{start}\n{body}\n{tail}"


def write_markdown(paths: list[Path], name: str, content: str) -> None:
    """Replace the region `name` of every file in `paths` (each written atomically); a file without the region
    raises MarkdownRegionError before any file is written."""
    for path in paths:
        if not path.is_file():
            raise MissingFileError(f"--markdown {path}: no such file")
    updated = {path: replace_region(path.read_bytes().decode("utf-8"), name, content, str(path)) for path in paths}
    for path, text in updated.items():
        if text.encode("utf-8") != path.read_bytes():
            write_atomic(path, text)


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
    parser.add_argument("--markdown", type=Path, nargs="+", default=None, metavar="FILE",
                        help="write Table II into the region --table of each FILE (`<!-- table:NAME -->` to "
                             "`<!-- /table -->`); the rest of each file stays as it is")
    parser.add_argument("--table", default=None, metavar="NAME", help="the region --markdown writes")
    parser.add_argument("--command", action="append", default=None, metavar="LINE",
                        help="with --markdown: a command line shown under the table (repeatable; default: each "
                             "row's command line, from its run directories' overrides)")
    args = parser.parse_args(argv)
    if (args.markdown is None) != (args.table is None):
        parser.error("--markdown and --table go together")
    if args.markdown is not None and args.classes:
        parser.error("--classes is not a column of Table II (--markdown)")
    runs, skipped = [], []
    for path in args.runs:
        run = load_run(path, args.split)
        (runs.append(run) if run is not None else skipped.append(str(path)))
    if skipped:
        print(f"no {args.split} metrics in: {' '.join(skipped)}", file=sys.stderr)
    if not runs:
        raise SystemExit(f"no run directory with metrics of the {args.split} split among the arguments")
    rows = table_rows(runs, args.baseline)
    if args.markdown is not None:
        table = format_table_ii(rows, args.command)
        try:
            write_markdown(args.markdown, args.table, table)
        except UserError as error:
            print(f"Error: {error}", file=sys.stderr)
            raise SystemExit(2) from None
        print(table)
        print(f"{args.table}: {' '.join(map(str, args.markdown))}", file=sys.stderr)
    else:
        table = format_table(rows, args.times, args.classes)
        print(table)
    if args.plot is not None:
        import matplotlib.pyplot as plt

        plt.close(plot_class_amota(rows, args.plot))
        print(f"per-class AMOTA of {len(rows)} rows: {args.plot}")
    return table


if __name__ == "__main__":
    main()
