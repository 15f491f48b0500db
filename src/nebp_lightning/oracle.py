"""The oracle ceiling of NEBP+: f_omega and f_rho set from the ground truth in place of the networks.

With the labels training uses (data/labels.py: detections matched to annotations, PO identities carried by
`SceneLabels`), the oracle coefficients are
    f_omega^j = 1 for an object-originated detection, 0 for a false alarm (f_gt_omega of the paper);
    f_rho^{ij} = affinity_value (large positive) for the pair of PO i and measurement j carrying the same
                identity, 0 (off: relu(f_rho) = 0) otherwise;
and enter the BP messages through the same enhancement as the networks' (nn/enhancement.py). Either
coefficient can be left to BP (f_omega = 1, f_rho = 0) to see where the gain comes from.
"""

from __future__ import annotations

import torch

from nebp_lightning.bp.tracker import MultiClassTracker, StepContext
from nebp_lightning.data.labels import SceneLabels, association_targets, false_alarm_targets
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.enhancement import enhance_messages


def oracle_coefficients(po_instance: torch.Tensor, meas_instance: torch.Tensor, pair_mask: torch.Tensor,
                        false_alarm: bool = True, affinity: bool = True, affinity_value: float = 10.0,
                        dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """(f_rho [I, J], f_omega [J]) from the identities of the legacy POs [I] and the measurements [J] (-1: none);
    f_rho is affinity_value on the true pairs inside pair_mask [I, J]."""
    num_meas = len(meas_instance)
    f_omega = false_alarm_targets(meas_instance, dtype) if false_alarm else torch.ones(num_meas, dtype=dtype)
    f_rho = torch.zeros(len(po_instance), num_meas, dtype=dtype)
    if affinity:
        f_rho = affinity_value * association_targets(po_instance, meas_instance, dtype) * pair_mask
    return f_rho, f_omega


class OracleEnhancer:
    """`enhance_for(frame)` for `track_scenes`: the per-class oracle hooks of each frame.

    The PO identities of frame k are those after the update of frame k-1, read from the tracker's state when
    frame k is asked for (as training labels its pairs); a new scene resets them.
    """

    def __init__(self, tracker: MultiClassTracker, false_alarm: bool = True, affinity: bool = True,
                 affinity_value: float = 10.0) -> None:
        if not (false_alarm or affinity):
            raise ConfigError("oracle.false_alarm and oracle.affinity are both false: that is plain BP "
                              "(experiment=bp)")
        if not affinity_value > 0:
            raise ConfigError(f"oracle.affinity_value must be positive, got {affinity_value!r}")
        self.tracker = tracker
        self.false_alarm, self.affinity, self.affinity_value = bool(false_alarm), bool(affinity), float(affinity_value)
        self._scene, self._prev, self._labels = None, None, None

    def __call__(self, frame) -> dict:
        if frame.scene_token != self._scene:
            self._scene, self._prev = frame.scene_token, None
            self._labels = SceneLabels(self.tracker.trackers)
        if self._prev is not None:
            self._labels.update(self._prev, {name: t.tracks() for name, t in self.tracker.trackers.items()})
        self._prev = frame
        return {name: self.hook(name) for name in self.tracker.trackers}

    def hook(self, class_name: str):
        def enhance(ctx: StepContext) -> tuple[torch.Tensor, torch.Tensor]:
            meas_instance = ctx.detections.gt_instance
            if meas_instance is None:
                raise ConfigError("the oracle needs labelled detections (a split with annotations): class "
                                  f"{class_name} has gt_instance None")
            po_instance = self._labels.po_instance(class_name, ctx.legacy.ids.tolist())
            f_rho, f_omega = oracle_coefficients(po_instance, meas_instance, ctx.pair_mask, self.false_alarm,
                                                 self.affinity, self.affinity_value, ctx.messages.beta.dtype)
            return enhance_messages(ctx.messages.beta, ctx.xi, f_rho, f_omega, ctx.pair_mask)

        return enhance
