"""Collect the final metrics of run directories into one Markdown table (e.g. the Table II rows).

    python scripts/collect_results.py outputs/bp/runs/* outputs/nebp_plus/runs/* outputs/*/multiruns/*/*

Each directory needs `metrics_summary.json` (written by eval.py, and by train.py's final validation) and
`.hydra/config.yaml` (for the experiment name); `train.log` wall time is not read: pass --times to add the
modification-time span of the run directory.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml


def describe(run: Path) -> dict | None:
    summary_path = run / "metrics_summary.json"
    if not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text())
    config_path = run / ".hydra" / "config.yaml"
    config = yaml.safe_load(config_path.read_text()) if config_path.is_file() else {}
    files = [p.stat().st_mtime for p in run.rglob("*") if p.is_file()]
    return {"run": str(run), "task": config.get("task_name", run.name), "amota": summary["amota"],
            "amotp": summary["amotp"], "ids": summary["ids"], "recall": summary["recall"],
            "minutes": (max(files) - min(files)) / 60.0 if files else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--times", action="store_true", help="add the wall time of each run (file times)")
    args = parser.parse_args()
    rows = [row for row in map(describe, args.runs) if row is not None]
    if not rows:
        raise SystemExit("no run directory with a metrics_summary.json among the arguments")
    head = "| run | AMOTA | AMOTP | IDS | recall |" + (" minutes |" if args.times else "")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for row in rows:
        line = f"| {row['task']} | {row['amota']:.3f} | {row['amotp']:.3f} | {int(row['ids'])} | {row['recall']:.3f} |"
        print(line + (f" {row['minutes']:.1f} |" if args.times else ""))


if __name__ == "__main__":
    main()
