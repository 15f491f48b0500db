"""Progress inside the official devkit's evaluation (``devkit_progress()``), which prints nothing of its own
while it evaluates unless verbose (then a line per threshold on stdout).

The devkit's ``TrackingEval.evaluate`` runs one ``TrackingEvaluation.accumulate`` per class; each makes one
pass over the split (``accumulate_threshold(None)``: the scores that fix the recall thresholds) and one more per
distinct achieved threshold, at most ``TrackingMetricData.nelem`` (40). While the context is active both
methods advance a bar of ``steps_per_class()`` steps per class (a class's skipped thresholds, or the whole
class when the split holds none of it, are counted when it ends), named by the class being evaluated, and
each class's time goes to the run's log. The methods themselves run unchanged: the metrics are the devkit's.
"""

from __future__ import annotations

import contextlib
import sys
import time
from typing import Iterator

from nebp_lightning.logs import to_run_log
from nebp_lightning.progress import bar


def steps_per_class() -> int:
    """The passes over the split of one class at most: the threshold search and one per recall threshold."""
    from nuscenes.eval.tracking.data_classes import TrackingMetricData

    return 1 + TrackingMetricData.nelem


@contextlib.contextmanager
def devkit_progress(num_classes: int, enabled: bool = True) -> Iterator[None]:
    """A bar (progress.bar: tqdm on a terminal, a line every 30 s in a log) over the devkit's passes of
    `num_classes` classes, drawn to the stderr of now (the devkit's own output may be silenced inside)."""
    if not enabled:
        yield
        return
    from nuscenes.eval.tracking.algo import TrackingEvaluation

    steps = steps_per_class()
    progress = bar(None, "devkit TrackingEval", total=num_classes * steps, unit="pass", file=sys.stderr)
    accumulate, accumulate_threshold = TrackingEvaluation.accumulate, TrackingEvaluation.accumulate_threshold

    def accumulate_with_progress(self):
        end, start = progress.n + steps, time.perf_counter()
        progress.set_postfix_str(f"class {self.class_name}", refresh=False)
        try:
            return accumulate(self)
        finally:
            progress.update(max(0, end - progress.n))
            to_run_log(f"devkit TrackingEval: class {self.class_name} ({end // steps} of {num_classes}) "
                       f"in {time.perf_counter() - start:.1f} s")

    def accumulate_threshold_with_progress(self, *args, **kwargs):
        result = accumulate_threshold(self, *args, **kwargs)
        progress.update(1)
        return result

    TrackingEvaluation.accumulate = accumulate_with_progress
    TrackingEvaluation.accumulate_threshold = accumulate_threshold_with_progress
    try:
        yield
    finally:
        TrackingEvaluation.accumulate, TrackingEvaluation.accumulate_threshold = accumulate, accumulate_threshold
        progress.close()
