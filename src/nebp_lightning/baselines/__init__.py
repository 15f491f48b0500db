"""Baseline trackers (not the paper's method): reference points for the BP tracker and NEBP+."""

from nebp_lightning.baselines.greedy import CENTERPOINT_DISTANCE, GreedyTracker

__all__ = ["CENTERPOINT_DISTANCE", "GreedyTracker"]
