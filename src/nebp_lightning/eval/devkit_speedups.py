"""Faster runs of the official devkit evaluation with bit-identical results (``devkit_speedups()``).

While the context is active (one devkit run, restored afterwards):
- ``sklearn.metrics.pairwise.euclidean_distances``, which the devkit calls for every frame of every class and
  threshold, is ``fast.center_distances`` for float64 matrices: the same operations without scikit-learn's
  input validation, which cost more than the distances themselves;
- ``MOTAccumulatorCustom.merge_event_dataframes``, which maps every event row through Python lambdas and
  concatenates the scenes one by one (quadratic in the number of scenes), builds the same table (same
  rows in the same order, same frame offsets, same renamed ids) with vectorised maps and one concatenation;
- the devkit's FRAG, TID and LGD metric functions (a pandas filter of the whole event table per ground-truth
  object and threshold, quadratic in the number of scenes) are ``fast.object_metrics`` over the same events:
  the same counts, and TID / LGD are sums of multiples of 0.5, exact in any order.
Measured in ``scripts/bench_eval.py``; the equality with the stock devkit is tested in ``tests/test_fast_eval.py``.
"""

from __future__ import annotations

import contextlib

import numpy as np

from nebp_lightning.eval.fast.matching import center_distances
from nebp_lightning.eval.fast.metrics import ObjectMetrics, object_metrics


def _euclidean_distances(original):
    def distances(X, Y=None, **kwargs):
        if (not kwargs and isinstance(X, np.ndarray) and isinstance(Y, np.ndarray) and X.ndim == Y.ndim == 2
                and X.dtype == Y.dtype == np.float64 and X is not Y):
            return center_distances(X, Y)
        return original(X, Y, **kwargs)

    return distances


def _object_metrics_of(df) -> ObjectMetrics:
    """object_metrics of a motmetrics event table (its MATCH, SWITCH and MISS events with an object id)."""
    import pandas as pd

    noraw = df.noraw
    present = noraw["OId"].notna().to_numpy()
    obj = pd.factorize(noraw["OId"].to_numpy()[present])[0]
    frame = noraw.index.get_level_values(0).to_numpy()[present]
    miss = noraw["Type"].to_numpy()[present] == "MISS"
    return object_metrics(obj.astype(np.int64), frame.astype(np.int64), miss.astype(bool))


def _merge_event_dataframes(original):
    def merge(dfs, update_frame_indices=True, update_oids=True, update_hids=True, return_mappings=False):
        if not (update_frame_indices and update_oids and update_hids) or return_mappings:
            return original(dfs, update_frame_indices, update_oids, update_hids, return_mappings)
        import pandas as pd
        from nuscenes.eval.tracking.mot import MOTAccumulatorCustom

        parts = []
        frames_max, frames_distinct = None, 0  # of the events merged so far
        counters = {"OId": 0, "HId": 0}
        for df in dfs:
            if isinstance(df, MOTAccumulatorCustom):
                df = df.events
            copy = df.copy()
            # As motmetrics: the next frame id is max(last id + 1, number of distinct ids), 0 at first.
            offset = 0 if frames_max is None else max(frames_max + 1, frames_distinct)
            if not copy.index.empty:
                frames = copy.index.get_level_values(0).to_numpy() + offset
                copy.index = pd.MultiIndex.from_arrays([frames, copy.index.get_level_values(1).to_numpy()],
                                                       names=copy.index.names)
                frames_max = int(frames.max()) if frames_max is None else max(frames_max, int(frames.max()))
                frames_distinct += len(np.unique(frames))  # offsets keep the scenes' frame ids apart
            for column in ("OId", "HId"):
                codes, uniques = pd.factorize(copy[column])  # order of first appearance, NaN -> -1
                labels = np.array([str(counters[column] + k) for k in range(len(uniques))] + [np.nan], dtype=object)
                copy[column] = pd.Series(labels[codes], index=copy.index, dtype=object)
                counters[column] += len(uniques)
            parts.append(copy)
        return pd.concat([MOTAccumulatorCustom.new_event_dataframe(), *parts])

    return merge


# The devkit registers these with explicit dependencies ['obj_frequencies']: same signature, no defaults.
def num_fragmentations_custom(df, obj_frequencies):
    return _object_metrics_of(df).fragmentations


def track_initialization_duration(df, obj_frequencies):
    return _object_metrics_of(df).tid


def longest_gap_duration(df, obj_frequencies):
    return np.nan if len(obj_frequencies.index) == 0 else _object_metrics_of(df).lgd


@contextlib.contextmanager
def devkit_speedups():
    """Patch the devkit's distance and per-object metric functions for the duration of the context."""
    import sklearn.metrics.pairwise as pairwise
    from nuscenes.eval.tracking import utils as tracking_utils
    from nuscenes.eval.tracking.mot import MOTAccumulatorCustom

    patches = [
        (pairwise, "euclidean_distances", _euclidean_distances(pairwise.euclidean_distances)),
        (tracking_utils, "num_fragmentations_custom", num_fragmentations_custom),
        (tracking_utils, "track_initialization_duration", track_initialization_duration),
        (tracking_utils, "longest_gap_duration", longest_gap_duration),
    ]
    merge = MOTAccumulatorCustom.__dict__["merge_event_dataframes"]  # the staticmethod object itself
    patches.append((MOTAccumulatorCustom, "merge_event_dataframes",
                    staticmethod(_merge_event_dataframes(merge.__func__))))
    saved = [(module, name, module.__dict__[name] if isinstance(module, type) else getattr(module, name))
             for module, name, _ in patches]
    try:
        for module, name, replacement in patches:
            setattr(module, name, replacement)
        yield
    finally:
        for module, name, original in saved:
            setattr(module, name, original)
