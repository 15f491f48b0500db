"""Official nuScenes tracking submission and evaluation through the nuscenes-devkit."""

from nebp_lightning.eval.devkit import DevkitEvaluationError, evaluate_tracking, summarize
from nebp_lightning.eval.submission import (
    DEFAULT_META,
    MAX_BOXES_PER_SAMPLE,
    SubmissionError,
    TrackBox,
    TrackingSubmission,
    load_submission,
    tracking_score,
    yaw_to_quaternion,
)

__all__ = [
    "DEFAULT_META",
    "MAX_BOXES_PER_SAMPLE",
    "DevkitEvaluationError",
    "SubmissionError",
    "TrackBox",
    "TrackingSubmission",
    "evaluate_tracking",
    "load_submission",
    "summarize",
    "tracking_score",
    "yaw_to_quaternion",
]
