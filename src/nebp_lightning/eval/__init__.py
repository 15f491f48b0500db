"""Official nuScenes tracking submission and evaluation through the nuscenes-devkit."""

from nebp_lightning.eval.devkit import evaluate_tracking, summarize
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.eval.protocol import DevkitEvaluationError
from nebp_lightning.eval.submission import (
    DEFAULT_META,
    MAX_BOXES_PER_SAMPLE,
    SubmissionError,
    TrackBox,
    TrackingSubmission,
    load_submission,
    yaw_to_quaternion,
)

__all__ = [
    "DEFAULT_META",
    "MAX_BOXES_PER_SAMPLE",
    "DevkitEvaluationError",
    "SubmissionError",
    "OutputPolicy",
    "TrackBox",
    "TrackingSubmission",
    "evaluate_tracking",
    "load_submission",
    "summarize",
    "yaw_to_quaternion",
]
