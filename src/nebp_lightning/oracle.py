"""The oracle ceiling of NEBP+: f_omega and f_rho set from the ground truth in place of the networks.

With the labels training uses (data/labels.py: detections matched to annotations, PO identities carried by
`SceneLabels`), the oracle coefficients are
    f_omega^j = 1 for an object-originated detection, 0 for a false alarm (f_gt_omega of the paper);
    f_rho^{ij} = affinity_value (large positive) for the pair of PO i and measurement j carrying the same
                identity, 0 (off: relu(f_rho) = 0) otherwise;
and enter the BP messages through the same enhancement as the networks' (nn/enhancement.py). Either
coefficient can be left to BP (f_omega = 1, f_rho = 0) to see where the gain comes from.

An imperfect false-alarm oracle (false_alarm_auc = A in (0.5, 1), not in the paper): how good must D_Far be
for a gain? Each detection j gets an evidence x_j ~ N(+m, 1) when object-originated and N(-m, 1) when a false
alarm, drawn independently for every detection and frame, with m = Phi^-1(A) / sqrt(2) so that x ranks the
detections with ROC AUC A; f_omega^j is its likelihood ratio p_1(x_j) / p_0(x_j) = exp(2 m x_j), the value a
calibrated D_Far of that AUC would give in the likelihood-ratio form (`false_alarm_likelihood_ratio`).
"""

from __future__ import annotations

import math

import torch

from nebp_lightning.bp.tracker import MultiClassTracker, StepContext
from nebp_lightning.data.labels import DEVKIT_GATE, SceneLabels, association_targets, false_alarm_targets
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.enhancement import enhance_messages, false_alarm_likelihood_ratio


def oracle_coefficients(po_instance: torch.Tensor, meas_instance: torch.Tensor, pair_mask: torch.Tensor,
                        false_alarm: bool = True, affinity: bool = True, affinity_value: float = 10.0,
                        dtype: torch.dtype = torch.float64, false_alarm_auc: float | None = None,
                        generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(f_rho [I, J], f_omega [J]) from the identities of the legacy POs [I] and the measurements [J] (-1: none);
    f_rho is affinity_value on the true pairs inside pair_mask [I, J]; with false_alarm_auc, f_omega is the
    likelihood ratio of an evidence of that AUC drawn from `generator` (module docstring)."""
    num_meas, device = len(meas_instance), meas_instance.device
    if not false_alarm:
        f_omega = torch.ones(num_meas, dtype=dtype, device=device)
    elif false_alarm_auc is None:
        f_omega = false_alarm_targets(meas_instance, dtype)
    else:
        f_omega = evidence_likelihood_ratio(false_alarm_targets(meas_instance, dtype), false_alarm_auc, generator)
    f_rho = torch.zeros(len(po_instance), num_meas, dtype=dtype, device=device)
    if affinity:
        f_rho = affinity_value * association_targets(po_instance, meas_instance, dtype) * pair_mask
    return f_rho, f_omega


def evidence_likelihood_ratio(is_true: torch.Tensor, auc: float, generator: torch.Generator | None = None
                              ) -> torch.Tensor:
    """exp(2 m x) with x ~ N(+-m, 1) by is_true [J] (1 / 0) and m = Phi^-1(auc) / sqrt(2): the likelihood
    ratio of an evidence that separates the two with ROC AUC auc; |log LR| clamped as the networks' LR
    (`false_alarm_likelihood_ratio` with u = 1)."""
    m = math.sqrt(2.0) * torch.special.ndtri(torch.tensor(float(auc), dtype=torch.float64)).item() / 2.0
    # drawn on the generator's device (the CPU for OracleEnhancer's), then moved: the stream does not depend on it
    device = generator.device if generator is not None else is_true.device
    noise = torch.randn(is_true.shape, generator=generator, dtype=is_true.dtype, device=device).to(is_true.device)
    x = m * (2.0 * is_true - 1.0) + noise
    return false_alarm_likelihood_ratio(2.0 * m * x, 1.0)


class OracleEnhancer:
    """`enhance_for(frame)` for `track_scenes`: the per-class oracle hooks of each frame.

    The PO identities of frame k are those after the update of frame k-1, read from the tracker's state when
    frame k is asked for (as training labels its pairs); a new scene resets them.
    """

    def __init__(self, tracker: MultiClassTracker, false_alarm: bool = True, affinity: bool = True,
                 affinity_value: float = 10.0, false_alarm_auc: float | None = None, seed: int = 0,
                 label_gate: tuple[float, float] = DEVKIT_GATE) -> None:
        if not (false_alarm or affinity):
            raise ConfigError("oracle.false_alarm and oracle.affinity are both false: that is plain BP "
                              "(experiment=bp)")
        if not affinity_value > 0:
            raise ConfigError(f"oracle.affinity_value must be positive, got {affinity_value!r}")
        if false_alarm_auc is not None and not (isinstance(false_alarm_auc, (int, float))
                                                and 0.5 < false_alarm_auc < 1.0):
            raise ConfigError(f"oracle.false_alarm_auc must be a number in (0.5, 1) or null (the exact oracle), "
                              f"got {false_alarm_auc!r}")
        if false_alarm_auc is not None and not false_alarm:
            raise ConfigError("oracle.false_alarm_auc needs oracle.false_alarm=true")
        self.tracker = tracker
        self.false_alarm, self.affinity, self.affinity_value = bool(false_alarm), bool(affinity), float(affinity_value)
        self.false_alarm_auc = None if false_alarm_auc is None else float(false_alarm_auc)
        self.generator = torch.Generator().manual_seed(int(seed))
        self._scene, self._prev, self._labels = None, None, None
        self.label_gate = tuple(label_gate)  # the PO identities' gate, that of the detections' labels

    def __call__(self, frame) -> dict:
        if frame.scene_token != self._scene:
            self._scene, self._prev = frame.scene_token, None
            self._labels = SceneLabels(self.tracker.trackers, self.label_gate)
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
                                                 self.affinity, self.affinity_value, ctx.messages.beta.dtype,
                                                 self.false_alarm_auc, self.generator)
            return enhance_messages(ctx.messages.beta, ctx.xi, f_rho, f_omega, ctx.pair_mask)

        return enhance
