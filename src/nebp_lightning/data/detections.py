"""Read and validate a nuScenes detection-results JSON (the output of any 3-D detector).

Format (nuScenes detection challenge): {"meta": {...}, "results": {sample_token: [box, ...]}} with every box
{sample_token, translation [x, y, z], size [w, l, h], rotation [w, x, y, z], velocity [vx, vy],
detection_name, detection_score, attribute_name}. Detections of the non-tracking detection classes
(barrier, construction_vehicle, traffic_cone) are dropped; everything else is checked and converted to
per-class `ClassDetections` with z = (x, y, vx, vy) in float64.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nebp_lightning.data.classes import NON_TRACKING_DETECTION_CLASSES, TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections

DETECTION_CLASSES: frozenset[str] = frozenset(TRACKING_CLASSES) | frozenset(NON_TRACKING_DETECTION_CLASSES)

# field -> number of values (None: a scalar)
_NUMERIC_FIELDS: dict[str, int | None] = {
    "translation": 3,
    "size": 3,
    "rotation": 4,
    "velocity": 2,
    "detection_score": None,
}


class DetectionsFormatError(ValueError):
    """A detection-results file does not follow the nuScenes format; the message names file and field."""


def yaw_of_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading (rotation about z) of unit quaternions [..., 4] in nuScenes order (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _numeric(value: Any, length: int | None) -> float | list[float] | None:
    """The value as float(s) when it has the expected shape, else None (non-finite values pass)."""
    if length is None:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return float(value) if ok else None
    if not isinstance(value, (list, tuple)) or len(value) != length:
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return None
    return [float(v) for v in value]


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
            raise DetectionsFormatError(f"{where}.{name}: expected {shape}, got {box[name]!r}")
        if not all(math.isfinite(v) for v in (value if isinstance(value, list) else [value])):
            raise DetectionsFormatError(f"{where}.{name}: not finite (NaN or inf): {box[name]!r}")
    if any(v < 0.0 for v in box["size"]):
        raise DetectionsFormatError(f"{where}.size: negative box size {box['size']!r}")
    if sum(v * v for v in box["rotation"]) < 1e-12:
        raise DetectionsFormatError(f"{where}.rotation: zero quaternion")
    name = box["detection_name"]
    if name not in DETECTION_CLASSES:
        raise DetectionsFormatError(
            f"{where}.detection_name: {name!r} is not a nuScenes detection class; expected one of "
            f"{sorted(DETECTION_CLASSES)}"
        )
    return name


def _stack(boxes: list[dict], name: str, length: int | None) -> np.ndarray | None:
    """[N, length] (or [N]) float64 array of one numeric field, or None if any box is not well formed."""
    try:
        values = np.array([b[name] for b in boxes])
    except (KeyError, TypeError, ValueError):
        return None
    shape = (len(boxes),) if length is None else (len(boxes), length)
    if values.shape != shape or values.dtype.kind not in "fi":
        return None
    values = values.astype(np.float64)
    return values if np.isfinite(values).all() else None


def _sample_arrays(boxes: list, where: str, sample_token: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Validated detection names [N] and numeric fields of one sample; a vectorised fast path, with a
    box-by-box check that names the first bad box and field when the fast path finds a problem."""
    arrays, names = None, None
    if all(isinstance(b, dict) for b in boxes):
        arrays = {name: _stack(boxes, name, length) for name, length in _NUMERIC_FIELDS.items()}
        try:
            names = np.array([b["detection_name"] for b in boxes], dtype=object)
            tokens_ok = all(b["sample_token"] == sample_token for b in boxes)
        except KeyError:
            tokens_ok = False
        ok = (tokens_ok and all(a is not None for a in arrays.values())
              and set(names.tolist()) <= DETECTION_CLASSES and (arrays["size"] >= 0).all()
              and ((arrays["rotation"] ** 2).sum(axis=1) >= 1e-12).all())
        if ok:
            return names, arrays
    for index, box in enumerate(boxes):
        _check_box(box, f"{where}[{index}]", sample_token)
    raise DetectionsFormatError(f"{where}: malformed boxes")  # not reached: _check_box raised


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


def load_detections(
    path: str | Path, valid_sample_tokens: set[str] | None = None
) -> dict[str, dict[str, ClassDetections]]:
    """Read a detection-results JSON: sample_token -> tracking class -> ClassDetections.

    Every tracking class is a key of every sample (empty ClassDetections when it has no detection).
    Raises FileNotFoundError for a missing file and DetectionsFormatError (a ValueError) naming the file,
    the sample token, the box index and the field for any malformed entry; a sample token that is not in
    `valid_sample_tokens` (when given) is an error too.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detections file {path} does not exist")
    try:
        with path.open() as f:
            data = json.load(f)
    except json.JSONDecodeError as err:
        raise DetectionsFormatError(
            f"{path}: not valid JSON: {err.msg} at line {err.lineno} column {err.colno} (char {err.pos})"
        ) from err
    except UnicodeDecodeError as err:
        raise DetectionsFormatError(f"{path}: not a text (UTF-8) JSON file: {err}") from err
    if not isinstance(data, dict) or "results" not in data:
        raise DetectionsFormatError(f"{path}: results: missing (expected {{'meta': ..., 'results': ...}})")
    results = data["results"]
    if not isinstance(results, dict):
        raise DetectionsFormatError(f"{path}: results: expected an object sample_token -> list of boxes")

    out: dict[str, dict[str, ClassDetections]] = {}
    for sample_token, boxes in results.items():
        if valid_sample_tokens is not None and sample_token not in valid_sample_tokens:
            raise DetectionsFormatError(
                f"{path}: results[{sample_token!r}]: sample token is not in the data set"
            )
        if not isinstance(boxes, list):
            raise DetectionsFormatError(f"{path}: results[{sample_token!r}]: expected a list of boxes")
        if not boxes:
            out[sample_token] = {name: ClassDetections.empty() for name in TRACKING_CLASSES}
            continue
        names, arrays = _sample_arrays(boxes, f"{path}: results[{sample_token!r}]", sample_token)
        out[sample_token] = {name: _class_detections(arrays, names == name) for name in TRACKING_CLASSES}
    return out
