"""The devkit's tracking metrics, computed fast (``evaluate_fast``; ``devkit.evaluate_tracking(..., fast=True)``).

``loading`` reads the ground truth and predictions of a split as the devkit does, ``matching`` matches them as
motmetrics does, ``metrics`` computes the devkit's metrics and summary from the matched events, ``evaluate``
runs the three and writes the devkit's files.
"""

from nebp_lightning.eval.fast.evaluate import evaluate_fast
from nebp_lightning.eval.fast.loading import load_scenes
from nebp_lightning.eval.fast.matching import center_distances, class_frames, frame_events
from nebp_lightning.eval.fast.metrics import ObjectMetrics, object_metrics

__all__ = ["ObjectMetrics", "center_distances", "class_frames", "evaluate_fast", "frame_events", "load_scenes",
           "object_metrics"]
