"""Read and validate a nuScenes detection-results JSON (the output of any 3-D detector).

Format (nuScenes detection challenge): {"meta": {...}, "results": {sample_token: [box, ...]}} with every box
{sample_token, translation [x, y, z], size [w, l, h], rotation [w, x, y, z], velocity [vx, vy],
detection_name, detection_score, attribute_name}. Detections of the non-tracking detection classes
(barrier, construction_vehicle, traffic_cone) are dropped; everything else is checked and converted to
per-class `ClassDetections` with z = (x, y, vx, vy) in float64.

Real detector files hold up to 500 boxes per sample (a nuScenes val file is ~1.3 GB), so the file's bytes
are split by msgspec into one raw slice per sample without building Python objects for the
rest; each sample is decoded into typed boxes and converted to arrays at once. Anything the fast path
refuses is re-checked box by box (`_check_box`) for a message naming the file, sample, box index and field.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import torch

from nebp_lightning.data.classes import NON_TRACKING_DETECTION_CLASSES, TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.errors import MissingFileError, UserError
from nebp_lightning.progress import bar
from nebp_lightning.utf8 import check_utf8

DETECTION_CLASSES: frozenset[str] = frozenset(TRACKING_CLASSES) | frozenset(NON_TRACKING_DETECTION_CLASSES)

# field -> number of values (None: a scalar)
_NUMERIC_FIELDS: dict[str, int | None] = {
    "translation": 3,
    "size": 3,
    "rotation": 4,
    "velocity": 2,
    "detection_score": None,
}


_NUMBERS_PER_BOX = sum(length or 1 for length in _NUMERIC_FIELDS.values())


class DetectionsFormatError(UserError, ValueError):
    """A detection-results file does not follow the nuScenes format; the message names file and field."""


class _Box(msgspec.Struct):
    """One detection box as msgspec decodes it (booleans are not numbers; unknown fields are ignored)."""

    sample_token: str
    translation: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    velocity: tuple[float, float]
    detection_name: str
    detection_score: float


class _File(msgspec.Struct):
    results: dict[str, msgspec.Raw]


_BOXES = msgspec.json.Decoder(list[_Box])
_FILE = msgspec.json.Decoder(_File)


def yaw_of_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading (rotation about z) of unit quaternions [..., 4] in nuScenes order (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _numeric(value: Any, length: int | None) -> list[float] | None:
    """The value as a list of floats when it has the expected shape (a scalar: one float), else None.
    Non-finite values pass (checked by the caller); an integer too large for a float becomes inf."""
    values = [value] if length is None else value
    if not isinstance(values, (list, tuple)) or (length is not None and len(values) != length):
        return None
    if not all(_is_number(v) for v in values):
        return None
    out = []
    for v in values:
        try:
            out.append(float(v))
        except OverflowError:
            out.append(math.inf)
    return out


def _check_box(box: Any, where: str, sample_token: str) -> str:
    """Validate one box; returns its detection_name."""
    if not isinstance(box, dict):
        raise DetectionsFormatError(f"{where}: expected an object, got {type(box).__name__}")
    for name in ("sample_token", "detection_name", *_NUMERIC_FIELDS):
        if name not in box:
            raise DetectionsFormatError(f"{where}.{name}: missing")
    if box["sample_token"] != sample_token:
        raise DetectionsFormatError(
            f"{where}.sample_token: {box['sample_token']!r} differs from its results key {sample_token!r}"
        )
    for name, length in _NUMERIC_FIELDS.items():
        value = _numeric(box[name], length)
        shape = "a number" if length is None else f"a list of {length} numbers"
        if value is None:
            raise DetectionsFormatError(f"{where}.{name}: expected {shape}, got {_short(box[name])}")
        if not all(math.isfinite(v) for v in value):
            raise DetectionsFormatError(f"{where}.{name}: not finite (NaN, inf or too large): {_short(box[name])}")
    if any(v < 0.0 for v in box["size"]):
        raise DetectionsFormatError(f"{where}.size: negative box size {box['size']!r}")
    if sum(v * v for v in box["rotation"]) < 1e-12:
        raise DetectionsFormatError(f"{where}.rotation: zero quaternion")
    if not 0.0 <= box["detection_score"] <= 1.0:
        raise DetectionsFormatError(f"{where}.detection_score: {box['detection_score']!r} is outside [0, 1]")
    name = box["detection_name"]
    if name not in DETECTION_CLASSES:
        raise DetectionsFormatError(
            f"{where}.detection_name: {_short(name)} is not a nuScenes detection class; expected one of "
            f"{sorted(DETECTION_CLASSES)}"
        )
    return name


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _explain(raw: bytes, where: str, sample_token: str, reason: str) -> DetectionsFormatError:
    """The error for a sample the fast path refused: the first bad box and field, from a box-by-box check."""
    try:
        boxes = json.loads(bytes(raw))
    except RecursionError:
        return DetectionsFormatError(f"{where}: nested too deeply to be a list of boxes")
    except ValueError as err:
        return DetectionsFormatError(f"{where}: not valid JSON: {err}")
    if not isinstance(boxes, list):
        return DetectionsFormatError(f"{where}: expected a list of boxes, got {type(boxes).__name__}")
    try:
        for index, box in enumerate(boxes):
            _check_box(box, f"{where}[{index}]", sample_token)
    except RecursionError:
        return DetectionsFormatError(f"{where}: a box is nested too deeply")
    except DetectionsFormatError as err:
        return err
    return DetectionsFormatError(f"{where}: {reason}")


def _percent_hint(scores: np.ndarray) -> str:
    if scores.size and 1.0 < scores.max() <= 100.0 and scores.min() >= 0.0:
        return (" (the scores of this sample lie in [0, 100]: they look like percentages; nuScenes detection "
                "scores are probabilities in [0, 1], divide them by 100)")
    return ""


def _sample_arrays(raw: msgspec.Raw, where: str, sample_token: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Validated detection names [N] and numeric fields [N, ...] of one sample."""
    try:
        boxes = _BOXES.decode(raw)
    except (msgspec.ValidationError, msgspec.DecodeError) as err:
        raise _explain(raw, where, sample_token, str(err)) from None
    except RecursionError:
        raise DetectionsFormatError(f"{where}: nested too deeply to be a list of boxes") from None
    names = np.array([b.detection_name for b in boxes], dtype=object)
    # one flat pass over all numbers of the sample (2x faster than an array per field)
    flat = np.fromiter(itertools.chain.from_iterable(
        b.translation + b.size + b.rotation + b.velocity + (b.detection_score,) for b in boxes),
        dtype=np.float64, count=_NUMBERS_PER_BOX * len(boxes)).reshape(len(boxes), _NUMBERS_PER_BOX)
    arrays, start = {}, 0
    for name, length in _NUMERIC_FIELDS.items():
        arrays[name] = flat[:, start] if length is None else flat[:, start:start + length]
        start += length or 1
    scores = arrays["detection_score"]
    ok = (all(b.sample_token == sample_token for b in boxes) and set(names.tolist()) <= DETECTION_CLASSES
          and all(np.isfinite(a).all() for a in arrays.values()) and (arrays["size"] >= 0).all()
          and ((arrays["rotation"] ** 2).sum(axis=1) >= 1e-12).all()
          and ((scores >= 0.0) & (scores <= 1.0)).all())
    if not ok:
        err = _explain(raw, where, sample_token, "malformed boxes")
        raise DetectionsFormatError(f"{err}{_percent_hint(scores)}") from None
    return names, arrays


def _class_detections(arrays: dict[str, np.ndarray], mask: np.ndarray) -> ClassDetections:
    if not mask.any():
        return ClassDetections.empty()
    translation = arrays["translation"][mask]
    rotation = arrays["rotation"][mask]
    rotation = rotation / np.linalg.norm(rotation, axis=1, keepdims=True)
    return ClassDetections(
        z=torch.from_numpy(np.concatenate([translation[:, :2], arrays["velocity"][mask]], axis=1)),
        size=torch.from_numpy(arrays["size"][mask]),
        height=torch.from_numpy(translation[:, 2].copy()),
        yaw=torch.from_numpy(yaw_of_quaternion(rotation)),
        score=torch.from_numpy(arrays["detection_score"][mask]),
    )


def _split_samples(path: Path, buffer) -> dict[str, msgspec.Raw]:
    """sample_token -> the raw JSON slice of its box list; malformed files get the messages of Python's json."""
    try:
        return _FILE.decode(buffer).results
    except (msgspec.ValidationError, msgspec.DecodeError) as err:
        fast_error = err
    except RecursionError:
        raise DetectionsFormatError(f"{path}: nested too deeply to be a detection-results file") from None
    try:  # the slow path only to explain the error (and to accept NaN/Infinity literals, refused below)
        with path.open() as f:
            data = json.load(f)
    except json.JSONDecodeError as err:
        raise DetectionsFormatError(
            f"{path}: not valid JSON: {err.msg} at line {err.lineno} column {err.colno} (char {err.pos})"
        ) from None
    except UnicodeDecodeError as err:
        raise DetectionsFormatError(f"{path}: not a text (UTF-8) JSON file: {err}") from None
    except RecursionError:
        raise DetectionsFormatError(f"{path}: nested too deeply to be a detection-results file") from None
    if not isinstance(data, dict) or "results" not in data:
        raise DetectionsFormatError(f"{path}: results: missing (expected {{'meta': ..., 'results': ...}})")
    results = data["results"]
    if not isinstance(results, dict):
        raise DetectionsFormatError(f"{path}: results: expected an object sample_token -> list of boxes")
    for sample_token, boxes in results.items():
        where = f"{path}: results[{sample_token!r}]"
        if not isinstance(boxes, list):
            raise DetectionsFormatError(f"{where}: expected a list of boxes")
        for index, box in enumerate(boxes):
            _check_box(box, f"{where}[{index}]", sample_token)
    raise DetectionsFormatError(f"{path}: cannot be read: {fast_error}")


def load_detections(
    path: str | Path, valid_sample_tokens: set[str] | None = None, progress: bool = False
) -> dict[str, dict[str, ClassDetections]]:
    """Read a detection-results JSON: sample_token -> tracking class -> ClassDetections.

    Every tracking class is a key of every sample (empty ClassDetections when it has no detection).
    Raises FileNotFoundError for a missing file and DetectionsFormatError (a ValueError) naming the file,
    the sample token, the box index and the field for any malformed entry: a missing field, a wrong type
    (booleans are not numbers), a non-finite or out-of-range number, a score outside [0, 1] (percentages
    are named as such), an unknown class; a sample token that is not in `valid_sample_tokens` (when given)
    is an error too, and so is invalid UTF-8 anywhere in the file (its byte offset named). Memory: the file's
    bytes, the arrays, and one sample's Python objects at a time.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"detections file {path} does not exist")
    buffer = path.read_bytes()
    if not buffer.strip():
        raise DetectionsFormatError(f"{path}: not valid JSON: the file is empty")
    check_utf8(path, buffer, DetectionsFormatError)  # msgspec leaves unknown fields and meta unchecked
    samples = _split_samples(path, buffer)
    out: dict[str, dict[str, ClassDetections]] = {}
    for sample_token, raw in bar(samples.items(), f"parsing {path.name}", total=len(samples), unit="sample",
                                 enabled=progress):
        where = f"{path}: results[{sample_token!r}]"
        if valid_sample_tokens is not None and sample_token not in valid_sample_tokens:
            raise DetectionsFormatError(f"{where}: sample token is not in the data set")
        names, arrays = _sample_arrays(raw, where, sample_token)
        out[sample_token] = {name: _class_detections(arrays, names == name) for name in TRACKING_CLASSES}
    return out
