"""The output policy: which POs of a step are submitted, and with which tracking score (config
`tracker.output_policy`, conf/tracker/output_policy/default.yaml).

The devkit replaces every box's score by its track's mean score and sweeps a threshold over those means, so
the policy decides which tracks the recall range reaches first. A PO i of a step, with existence
probability r, detection score s (of the detection that last updated it) and m consecutive steps since a
detection last updated it, is submitted when

    r >= submit_threshold   and   m <= max_missed (no limit when max_missed is null)

with the tracking score

    arithmetic:  (w r + (1 - w) s) * missed_decay^m
    geometric:   r^w s^(1 - w) * missed_decay^m

where w = existence_weight. The defaults (0.01, arithmetic, w = 0.5, missed_decay 1, no limit) submit every
kept PO above 1 % existence with (r + s) / 2: NEBP submitted s + r (bp-mot.md), and the track means of
(r + s) / 2 rank tracks exactly as the means of r + s do while staying in [0, 1], as the format requires.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any, Mapping

import torch

from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.submission import TrackBox, yaw_to_quaternion

if TYPE_CHECKING:
    from nebp_lightning.bp.po_set import Tracks

OUTPUT_POLICY_KEY = "output_policy"  # the section of a tracker parameter file (tracker.params_file)


@dataclass(frozen=True)
class OutputPolicy:
    """PO -> submitted box and tracking score (module docstring).

    submit_threshold: POs with existence probability >= this are submitted.
    combine: "arithmetic" (w r + (1 - w) s) or "geometric" (r^w s^(1 - w)) of existence r and detection score s.
    existence_weight: w in [0, 1], the weight of the existence probability in the score.
    missed_decay: factor in (0, 1] applied to the score once per consecutive step without a detection.
    max_missed: a PO missed in more than this many consecutive steps is not submitted (None: no limit).
    """

    submit_threshold: float = 0.01
    combine: str = "arithmetic"
    existence_weight: float = 0.5
    missed_decay: float = 1.0
    max_missed: int | None = None

    def __post_init__(self) -> None:
        if self.combine not in ("arithmetic", "geometric"):
            raise ConfigError(f"output_policy.combine must be 'arithmetic' or 'geometric', got {self.combine!r}")
        for name, low, high in (("submit_threshold", 0.0, 1.0), ("existence_weight", 0.0, 1.0),
                                ("missed_decay", 0.0, 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ConfigError(f"output_policy.{name} must be a number in [{low}, {high}], got {value!r}")
        if self.missed_decay == 0.0:
            raise ConfigError("output_policy.missed_decay must be positive (1: no decay), got 0")
        if self.max_missed is not None and (isinstance(self.max_missed, bool) or int(self.max_missed) != self.max_missed
                                            or self.max_missed < 0):
            raise ConfigError(f"output_policy.max_missed must be a non-negative integer or null, got {self.max_missed!r}")

    @classmethod
    def from_config(cls, policy_cfg: Mapping | None, values: Mapping | None = None) -> "OutputPolicy":
        """The policy of `values` (a parameter file's section) with the non-null fields of a config node
        (`tracker.output_policy`) over them, the defaults for the rest; unknown keys raise naming the key."""
        merged = {**dict(values or {}), **{k: v for k, v in dict(policy_cfg or {}).items() if v is not None}}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(merged) - known)
        if unknown:
            raise ConfigError(f"output_policy: unknown setting(s) {unknown}; known: {sorted(known)}")
        return cls(**merged)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def score(self, existence: torch.Tensor, detection_score: torch.Tensor, misses: torch.Tensor) -> torch.Tensor:
        """The tracking scores of POs (float64 tensors of probabilities, misses counts), each in [0, 1]."""
        w = self.existence_weight
        if self.combine == "arithmetic":
            score = w * existence + (1.0 - w) * detection_score
        else:
            score = existence**w * detection_score ** (1.0 - w)
        return score * self.missed_decay ** misses.to(score.dtype) if self.missed_decay != 1.0 else score

    def submit(self, tracks: "Tracks", class_name: str, sample_token: str, id_prefix: str = "") -> list[TrackBox]:
        """The submission boxes of a step's tracks of one class."""
        existence = tracks.existence.detach().double().clamp(0.0, 1.0)
        keep = tracks.existence.detach() >= self.submit_threshold
        if self.max_missed is not None:
            keep &= tracks.misses <= self.max_missed
        if not bool(keep.any()):
            return []
        scores = self.score(existence[keep], tracks.score[keep].detach().double().clamp(0.0, 1.0),
                            tracks.misses[keep]).tolist()
        state = tracks.state[keep].detach().double().tolist()
        ids, size = tracks.ids[keep].tolist(), tracks.size[keep].detach().tolist()
        height, yaw = tracks.height[keep].detach().tolist(), tracks.yaw[keep].detach().tolist()
        return [
            TrackBox(sample_token=sample_token, translation=(s[0], s[1], h), size=tuple(sz),
                     rotation=yaw_to_quaternion(y), velocity=(s[2], s[3]), tracking_id=f"{id_prefix}{class_name}-{i}",
                     tracking_name=class_name, tracking_score=sc)
            for s, i, sz, h, y, sc in zip(state, ids, size, height, yaw, scores)
        ]
