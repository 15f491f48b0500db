"""What the clutter network D_Clu of a checkpoint learned: how much denser than BP's uniform clutter density f_FA
the false alarms of each class lie at a distance from an established PO of its own class and, with
model.networks.clutter.cross, of each other class (`nn/clutter.py density_ratios`; docs/results.md, "What the
clutter network learns"). Prints one table per class; --plot also draws them.

    python scripts/clutter_ratios.py --ckpt RUN/checkpoints/epoch_E.ckpt [--plot ratios.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nebp_lightning.errors import CheckpointError, UserError
from nebp_lightning.lit.checkpoint import load_module
from nebp_lightning.nn.clutter import ClutterNetwork, density_ratios

DISTANCES = (0.2, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)


def clutter_network(ckpt: Path) -> ClutterNetwork:
    """D_Clu of a train.py checkpoint (the model as eval.py loads it); a CheckpointError naming the path
    without one."""
    network = getattr(load_module(ckpt, None, None).networks, "clutter", None)
    if network is None:
        raise CheckpointError(f"{ckpt}: the model has no clutter network (it was trained without "
                              f"model/networks/clutter=intensity)")
    return network


def format_table(table: dict[str, dict[str, list[float]]], distances) -> str:
    lines = []
    for name, rows in table.items():
        lines.append(f"{name}: p_FA / f_FA at d m from an established PO of")
        lines.append("  " + f"{'d (m)':<12}" + "".join(f"{d:>8g}" for d in distances))
        lines += ["  " + f"{key:<12}" + "".join(f"{v:>8.1f}" for v in values) for key, values in rows.items()]
    return "\n".join(lines)


def plot(table: dict[str, dict[str, list[float]]], distances, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 4
    rows_ = -(-len(table) // columns)
    fig, axes = plt.subplots(rows_, columns, figsize=(3.4 * columns, 3.0 * rows_), sharey=True, squeeze=False)
    colours = {name: plt.cm.tab10(k) for k, name in enumerate(table)}  # one colour per PO class in every panel
    for ax, (name, rows) in zip(axes.flat, table.items()):
        for key, values in rows.items():
            ax.plot(distances, values, marker="o", ms=3, color="black" if key == "own" else colours[key],
                    lw=2.5 if key == "own" else 1.2, label="own class" if key == "own" else key)
        ax.set_yscale("log")
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{name} false alarms", fontsize=9)
        ax.set_xlabel("distance to the established PO (m)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("p_FA / f_FA")
    for ax in list(axes.flat)[len(table):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color="black", lw=2.5, label="own class")]
    handles += [plt.Line2D([], [], color=colours[name], lw=1.2, label=name) for name in table]
    list(axes.flat)[-1].legend(handles=handles, title="PO of class", loc="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", type=Path, required=True, help="a train.py checkpoint with a clutter network")
    parser.add_argument("--plot", type=Path, default=None, help="also draw the tables into this image file")
    args = parser.parse_args(argv)
    try:
        network = clutter_network(args.ckpt)
    except UserError as err:  # a missing file, not a checkpoint, no clutter network
        print(f"error: {err}", file=sys.stderr)
        return 2
    table = density_ratios(network, DISTANCES)
    print(format_table(table, DISTANCES))
    if args.plot is not None:
        plot(table, DISTANCES, args.plot)
        print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
