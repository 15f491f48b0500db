"""`eval.render_curves=true`: the devkit's per-class metric curves of a run, drawn into OUT/plots/.

The devkit's `TrackingEval.render` draws, from its metric data (`metrics_details.json`), one summary figure of
14 metrics and one figure per legacy metric (MOTA, MOTP, MT, ML, FAF, TP, FP, FN, IDS, FRAG, TID, LGD), each
metric against recall with one curve per class. Both evaluators write that file in the devkit's structure
(the fast one with the same values), so the figures are drawn from it with the devkit's own `summary_plot` and
`recall_metric_curve`, as PNG instead of the devkit's PDF, whichever evaluator ran.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from nebp_lightning.errors import MissingFileError

PLOTS_DIR = "plots"


def render_curves(output_dir: str | os.PathLike) -> list[Path]:
    """Draw OUT/plots/summary.png and OUT/plots/<metric>.png from OUT/metrics_details.json; returns the paths."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt
    from nuscenes.eval.tracking.constants import LEGACY_METRICS
    from nuscenes.eval.tracking.data_classes import TrackingMetricData, TrackingMetricDataList
    from nuscenes.eval.tracking.render import recall_metric_curve, summary_plot

    from nebp_lightning.eval.protocol import devkit_config

    output_dir = Path(output_dir)
    details = output_dir / "metrics_details.json"
    if not details.is_file():
        raise MissingFileError(f"eval.render_curves: {details} does not exist (the run evaluated nothing)")
    md_list = TrackingMetricDataList.deserialize(json.loads(details.read_text()), TrackingMetricData)
    cfg = devkit_config()
    plot_dir = output_dir / PLOTS_DIR
    plot_dir.mkdir(parents=True, exist_ok=True)
    paths = [plot_dir / "summary.png", *(plot_dir / f"{name}.png" for name in LEGACY_METRICS)]
    summary_plot(cfg, md_list, savepath=str(paths[0]))
    for name, path in zip(LEGACY_METRICS, paths[1:]):
        recall_metric_curve(cfg, md_list, name, savepath=str(path))
    plt.close("all")
    return paths
