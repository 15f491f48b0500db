"""Draw one scene of an evaluated run in bird's-eye view: ground-truth boxes, tracks coloured by identity, and
the evaluation's false positives, misses and identity switches marked (nebp_lightning.eval.scene_plot).

    python scripts/render_scene.py --run OUT --scene TOKEN_OR_NAME [--png PATH] [--no-tensorboard]

OUT is a run directory of eval.py (or train.py's final validation): its tracking_results.json, its
metrics_details.json (each class is drawn at the threshold its reported counts are taken at) and its data
config (.hydra/config.yaml). The PNG goes to OUT/plots/scene_<name>.png unless --png says where; when OUT has a
tensorboard/ directory the figure is also added there (tag scene/<name>). Prints each class's counts of the
scene: matched boxes (tp), false positives (fp), misses (fn), identity switches (ids). Exit code 2 with one
line on bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

from nebp_lightning.errors import UserError  # noqa: E402
from nebp_lightning.eval.scene_plot import figure, scene_view  # noqa: E402


def format_counts(counts: dict[str, dict[str, int]], thresholds: dict[str, float]) -> str:
    lines = [f"{'class':<12}{'threshold':>10}{'tp':>7}{'fp':>7}{'fn':>7}{'ids':>7}"]
    for name, values in counts.items():
        lines.append(f"{name:<12}{thresholds[name]:>10.3f}"
                     + "".join(f"{values[k]:>7d}" for k in ("tp", "fp", "fn", "ids")))
    total = {k: sum(v[k] for v in counts.values()) for k in ("tp", "fp", "fn", "ids")}
    lines.append(f"{'all':<12}{'':>10}" + "".join(f"{total[k]:>7d}" for k in ("tp", "fp", "fn", "ids")))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="an evaluated run directory")
    parser.add_argument("--scene", required=True, help="scene token or name (of the run's data.split)")
    parser.add_argument("--png", type=Path, default=None, help="where to write the PNG "
                        "(default OUT/plots/scene_<name>.png)")
    parser.add_argument("--no-tensorboard", action="store_true", help="do not add the figure to OUT/tensorboard")
    args = parser.parse_args(argv)
    try:
        view = scene_view(args.run, args.scene)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    fig = figure(view, f"{args.run.name}: scene {view.name}")
    png = args.png or args.run / "plots" / f"scene_{view.name}.png"
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    tensorboard = args.run / "tensorboard"
    if tensorboard.is_dir() and not args.no_tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(str(tensorboard)) as writer:
            writer.add_figure(f"scene/{view.name}", fig)
    print(format_counts(view.counts(), {name: marks.threshold for name, marks in view.marks.items()}))
    print(f"scene {view.name} ({view.token}): {png}" + (f", {tensorboard} (scene/{view.name})"
                                                        if tensorboard.is_dir() and not args.no_tensorboard else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
