"""What both evaluators (`eval.devkit`, the devkit's own; `eval.fast`) follow: the devkit's tracking config
`tracking_nips_2019` (class ranges, match distance, score thresholds, worst values), and the error either raises
when a submission cannot be evaluated against a data set."""

from __future__ import annotations

from nebp_lightning.errors import UserError

CONFIG_NAME = "tracking_nips_2019"


class DevkitEvaluationError(UserError, ValueError):
    """The devkit refused to evaluate a submission against a data set."""


def devkit_config():
    """The devkit's `TrackingConfig` of CONFIG_NAME."""
    from nuscenes.eval.common.config import config_factory

    return config_factory(CONFIG_NAME)
