"""The official nuScenes tracking submission: boxes, the tracking score, writer and reader.

File format (nuscenes-format.md, "Submissions"):
``{"meta": {...}, "results": {sample_token: [TrackBox.serialize(), ...]}}`` in global coordinates,
every sample token of the evaluated split present (``[]`` for a sample without boxes), at most
``MAX_BOXES_PER_SAMPLE`` boxes a sample.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from nebp_lightning.atomic import write_atomic
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError, MissingFileError, UserError
from nebp_lightning.utf8 import check_utf8

MAX_BOXES_PER_SAMPLE = 500

DEFAULT_META: dict[str, bool] = {
    "use_camera": False,
    "use_lidar": True,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}

_BOX_FIELDS = (
    "sample_token",
    "translation",
    "size",
    "rotation",
    "velocity",
    "tracking_id",
    "tracking_name",
    "tracking_score",
)
_VECTOR_LENGTHS = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2}
_CLASS_SET = frozenset(TRACKING_CLASSES)


class SubmissionError(UserError, ValueError):
    """A tracking submission (in memory or on disk) that the official evaluation would reject."""


def submission_meta(values: Mapping[str, Any] | None, key: str = "eval.meta") -> dict[str, bool]:
    """The submission's `meta` of a config section: each of the five modality flags (use_camera, use_lidar,
    use_radar, use_map, use_external) a boolean, the ones not given from ``DEFAULT_META``. A ConfigError
    naming ``key.flag`` for another key or a value that is not true / false (the nuScenes server reads these
    flags to list the entry's inputs)."""
    values = dict(values or {})
    unknown = sorted(set(values) - set(DEFAULT_META))
    if unknown:
        raise ConfigError(f"{key}.{unknown[0]}: not a submission meta flag; the flags are "
                          f"{', '.join(DEFAULT_META)}")
    for name, value in values.items():
        if not isinstance(value, bool):
            raise ConfigError(f"{key}.{name}={value!r}: must be true or false")
    return {**DEFAULT_META, **values}


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The quaternion (w, x, y, z) of a rotation by ``yaw`` radians about the z axis."""
    half = 0.5 * float(yaw)
    return (math.cos(half), 0.0, 0.0, math.sin(half))


@dataclass(frozen=True)
class TrackBox:
    """One tracked box of one sample, as the nuScenes tracking submission holds it (global frame).

    translation (x, y, z) in metres; size (width, length, height) in metres; rotation a quaternion
    (w, x, y, z); velocity (vx, vy) in m/s; tracking_id names the track; tracking_name is one of
    ``TRACKING_CLASSES``; tracking_score in [0, 1].
    """

    sample_token: str
    translation: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    velocity: tuple[float, float]
    tracking_id: str
    tracking_name: str
    tracking_score: float

    def serialize(self) -> dict[str, Any]:
        """The JSON-friendly dict of the submission format."""
        return {
            "sample_token": self.sample_token,
            "translation": [float(v) for v in self.translation],
            "size": [float(v) for v in self.size],
            "rotation": [float(v) for v in self.rotation],
            "velocity": [float(v) for v in self.velocity],
            "tracking_id": self.tracking_id,
            "tracking_name": self.tracking_name,
            # The devkit asserts type(tracking_score) == float: never let an int through.
            "tracking_score": float(self.tracking_score),
        }

    @classmethod
    def deserialize(cls, content: Mapping[str, Any], where: str = "box") -> "TrackBox":
        """The box of a serialized dict; ``where`` (e.g. file and sample token) goes into error messages."""
        missing = [name for name in _BOX_FIELDS if name not in content]
        if missing:
            raise SubmissionError(f"{where}: missing field(s) {', '.join(missing)}")
        try:
            vectors = {name: tuple(float(v) for v in content[name]) for name in _VECTOR_LENGTHS}
            score = float(content["tracking_score"])
        except (TypeError, ValueError) as error:
            raise SubmissionError(f"{where}: a numeric field is not numeric ({error})") from None
        box = cls(
            sample_token=content["sample_token"],
            translation=vectors["translation"],
            size=vectors["size"],
            rotation=vectors["rotation"],
            velocity=vectors["velocity"],
            tracking_id=content["tracking_id"],
            tracking_name=content["tracking_name"],
            tracking_score=score,
        )
        box.validate(where)
        return box

    def validate(self, where: str = "box") -> None:
        """Raise SubmissionError naming the field when the devkit would reject (or mis-evaluate) this box."""
        problem = self.problem()
        if problem is not None:
            raise SubmissionError(f"{where}: {problem}")

    def problem(self) -> str | None:
        """What the devkit would reject (or mis-evaluate) in this box, naming the field; None when it is valid.
        (`validate` raises it; `TrackingSubmission.add` formats the box's place only for a bad box.)"""
        if self._plainly_valid():
            return None
        if not isinstance(self.sample_token, str) or not self.sample_token:
            return f"sample_token must be a non-empty string, got {self.sample_token!r}"
        for name, length in _VECTOR_LENGTHS.items():
            values = getattr(self, name)
            if len(values) != length:
                return f"{name} must have {length} values, got {len(values)}"
            if not all(map(math.isfinite, values)):
                return f"{name} must be finite, got {tuple(values)}"
        if not isinstance(self.tracking_id, str) or not self.tracking_id:
            return f"tracking_id must be a non-empty string, got {self.tracking_id!r}"
        if self.tracking_name not in TRACKING_CLASSES:
            return f"tracking_name {self.tracking_name!r} is not a tracking class {TRACKING_CLASSES}"
        if not (math.isfinite(self.tracking_score) and 0.0 <= self.tracking_score <= 1.0):
            return f"tracking_score must be in [0, 1], got {self.tracking_score!r}"
        return None

    def _plainly_valid(self) -> bool:
        """The common case in one expression (430,000 boxes at nuScenes scale): the right lengths, a finite sum
        of every number (NaN and inf propagate; a sum that overflows goes to the field-by-field check), a
        known class and a score in [0, 1]."""
        t, s, r, v = self.translation, self.size, self.rotation, self.velocity
        try:
            return (type(self.sample_token) is str and self.sample_token != "" and type(self.tracking_id) is str
                    and self.tracking_id != "" and self.tracking_name in _CLASS_SET
                    and len(t) == 3 and len(s) == 3 and len(r) == 4 and len(v) == 2
                    and math.isfinite(sum(t) + sum(s) + sum(r) + sum(v) + self.tracking_score)
                    and 0.0 <= self.tracking_score <= 1.0)
        except TypeError:  # a value that is not a number: the field-by-field check names it
            return False


class TrackingSubmission:
    """The tracking results of one split: collects TrackBoxes per sample and writes the submission file.

    ``sample_tokens`` are all the samples of the evaluated split; each appears in the file, with ``[]``
    when no box was added for it. ``meta`` defaults to ``DEFAULT_META`` (LiDAR-only).
    """

    def __init__(self, sample_tokens: Iterable[str], meta: Mapping[str, Any] | None = None):
        self.meta: dict[str, Any] = dict(DEFAULT_META if meta is None else meta)
        self.results: dict[str, list[TrackBox]] = {}
        for token in sample_tokens:
            if not isinstance(token, str) or not token:
                raise SubmissionError(f"sample_tokens: every sample token must be a non-empty string, got {token!r}")
            self.results.setdefault(token, [])

    def add(self, boxes: Iterable[TrackBox]) -> None:
        """Validate and add boxes (any samples of the split, in any order)."""
        for box in boxes:
            problem = box.problem()
            if problem is not None:
                raise SubmissionError(f"box {box.tracking_id!r} of sample {box.sample_token!r}: {problem}")
            if box.sample_token not in self.results:
                raise SubmissionError(f"sample_token {box.sample_token!r} of box {box.tracking_id!r} is not in the split")
            self.results[box.sample_token].append(box)

    def num_boxes(self) -> int:
        return sum(len(boxes) for boxes in self.results.values())

    def capped(self) -> dict[str, list[TrackBox]]:
        """The boxes per sample; a sample with more than 500 boxes keeps its 500 highest scores (warned)."""
        results: dict[str, list[TrackBox]] = {}
        for token, boxes in self.results.items():
            if len(boxes) > MAX_BOXES_PER_SAMPLE:
                warnings.warn(
                    f"sample {token!r}: {len(boxes)} boxes, keeping the {MAX_BOXES_PER_SAMPLE} highest scores",
                    stacklevel=2,
                )
                boxes = sorted(boxes, key=lambda box: box.tracking_score, reverse=True)[:MAX_BOXES_PER_SAMPLE]
            results[token] = boxes
        return results

    def serialize(self) -> dict[str, Any]:
        """The submission dict (see `capped`)."""
        return {"meta": self.meta,
                "results": {token: [box.serialize() for box in boxes] for token, boxes in self.capped().items()}}

    def write(self, path: str | os.PathLike) -> Path:
        """Write the submission JSON atomically (`atomic.write_atomic`) and return its path.

        A crash while writing leaves any file already at ``path`` as it was and no partial file.
        """
        # msgspec encodes the TrackBox dataclasses field by field (the same JSON as `serialize`, 10x faster at
        # nuScenes scale: 430,000 boxes). It writes NaN / inf as null: where a null appears, the boxes are
        # validated to name the bad one (as json's allow_nan=False refused it) before anything is written.
        results = msgspec.json.encode(self.capped())
        if b"null" in results:
            for token, boxes in self.results.items():
                for box in boxes:
                    box.validate(where=f"box {box.tracking_id!r} of sample {token!r}")
        return write_atomic(path, b'{"meta": ' + msgspec.json.encode(self.meta) + b', "results": ' + results + b"}")


def load_submission(path: str | os.PathLike) -> TrackingSubmission:
    """Read and validate a tracking submission file; its sample tokens are the keys of ``results``."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"tracking submission {path} does not exist")
    check_utf8(path, error=SubmissionError)
    try:
        with path.open(encoding="utf-8") as file:
            content = json.load(file)
    except json.JSONDecodeError as error:
        raise SubmissionError(f"{path}: not valid JSON ({error})") from None
    for field in ("meta", "results"):
        if not isinstance(content, dict) or not isinstance(content.get(field), dict):
            raise SubmissionError(f"{path}: field {field!r} must be a JSON object")
    submission = TrackingSubmission(content["results"].keys(), meta=content["meta"])
    for token, serialized in content["results"].items():
        if not isinstance(serialized, list):
            raise SubmissionError(f"{path}: results[{token!r}] must be a list of boxes")
        boxes = [TrackBox.deserialize(box, where=f"{path}: results[{token!r}][{k}]") for k, box in enumerate(serialized)]
        for k, box in enumerate(boxes):
            if box.sample_token != token:
                raise SubmissionError(
                    f"{path}: results[{token!r}][{k}] has sample_token {box.sample_token!r}, not its key"
                )
        submission.add(boxes)
    return submission
