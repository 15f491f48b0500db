"""Raw detector output: a detection-results file padded the way a real detector's file is.

Real nuScenes detection files (CenterPoint, FocalFormer3D, every leaderboard entry) carry up to 500 boxes per
sample: the good boxes, and a long low-score tail. `pad_results` turns a clean results dict into such a file,
keeping every original box with its score (the raw file is a superset of the clean one) and adding per
sample, until it holds `boxes_per_sample` boxes:

- other-class hypotheses at the same place: for every tracking-class box, `other_class_per_box` boxes of
  other classes (tracking and non-tracking) at its centre + N(0, 0.3^2) per axis, with its size and velocity
  (+ N(0, 0.5^2)), score Beta(1.2, 10);
- shifted copies: for every tracking-class box, `shifted_per_box` boxes of its class at its centre
  + N(0, shifted_std^2) per axis, velocity + N(0, 0.5^2), score Beta(1.2, 10);
- scattered background boxes: uniform on the ROI square around the ego position, classes uniform over the
  detection classes, zero-mean N(0, 1) velocity, score Beta(1, 14);
so that the tail's scores are mostly below 0.15 (Beta(1.2, 10) exceeds 0.15 with probability 0.17, Beta(1, 14)
with 0.10). When the candidates exceed the budget, the highest-scored ones are kept (a detector's top-k).

`ensure_raw_detections(root, clean, version, seed, roi_half_width)` writes `<clean stem>_raw.json` next to the
clean file on first use (atomically) from the clean file and the ego poses; it is a pure function of both and
of the seed.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np

from nebp_lightning.atomic import atomic_open
from nebp_lightning.data.classes import NON_TRACKING_DETECTION_CLASSES, TRACKING_CLASSES

RAW_BOXES_PER_SAMPLE = 500
ALL_CLASSES: tuple[str, ...] = tuple(TRACKING_CLASSES) + tuple(NON_TRACKING_DETECTION_CLASSES)


def _yaw(rotation: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(rotation[:, 3], rotation[:, 0])


def _boxes(token: str, xy, z, size, yaw, velocity, names, score) -> list[dict]:
    """Result-box dicts from columns (rounded as the clean files are)."""
    translation = np.round(np.column_stack([xy, z]), 4).tolist()
    rotation = np.round(np.column_stack([np.cos(yaw / 2), np.zeros((len(yaw), 2)), np.sin(yaw / 2)]), 6).tolist()
    columns = zip(translation, np.round(size, 4).tolist(), rotation, np.round(velocity, 4).tolist(), names,
                  np.round(np.clip(score, 1e-4, 1.0), 4).tolist())
    return [{"sample_token": token, "translation": t, "size": s, "rotation": r, "velocity": v, "detection_name": n,
             "detection_score": c, "attribute_name": ""} for t, s, r, v, n, c in columns]


def pad_sample(token: str, boxes: list[dict], ego_xy, rng: np.random.Generator,
               boxes_per_sample: int = RAW_BOXES_PER_SAMPLE, roi_half_width: float = 54.0,
               other_class_per_box: int = 3, shifted_per_box: int = 4, shifted_std: float = 1.5) -> list[dict]:
    """The boxes of one sample padded to boxes_per_sample (see the module docstring), in random order."""
    budget = boxes_per_sample - len(boxes)
    if budget <= 0:
        return list(boxes)
    tracked = [b for b in boxes if b["detection_name"] in TRACKING_CLASSES]
    m, k_other, k_shift = len(tracked), other_class_per_box, shifted_per_box
    xy = np.array([b["translation"][:2] for b in tracked], dtype=float).reshape(m, 2)
    z = np.array([b["translation"][2] for b in tracked], dtype=float)
    size = np.array([b["size"] for b in tracked], dtype=float).reshape(m, 3)
    yaw = _yaw(np.array([b["rotation"] for b in tracked], dtype=float).reshape(m, 4))
    vel = np.array([b["velocity"] for b in tracked], dtype=float).reshape(m, 2)
    own = np.array([ALL_CLASSES.index(b["detection_name"]) for b in tracked], dtype=int)
    # k_other distinct other classes per box: the smallest random keys, the box's own class excluded
    keys = rng.random((m, len(ALL_CLASSES)))
    keys[np.arange(m), own] = np.inf
    other = np.argsort(keys, axis=1)[:, :k_other].reshape(-1)
    n_b = max(0, budget - m * (k_other + k_shift))
    columns = [
        (np.repeat(xy, k_other, 0) + rng.normal(0.0, 0.3, (m * k_other, 2)), np.repeat(z, k_other),
         np.repeat(size, k_other, 0), np.repeat(yaw, k_other),
         np.repeat(vel, k_other, 0) + rng.normal(0.0, 0.5, (m * k_other, 2)), other, rng.beta(1.2, 10.0, m * k_other)),
        (np.repeat(xy, k_shift, 0) + rng.normal(0.0, shifted_std, (m * k_shift, 2)), np.repeat(z, k_shift),
         np.repeat(size, k_shift, 0), np.repeat(yaw, k_shift) + rng.normal(0.0, 0.3, m * k_shift),
         np.repeat(vel, k_shift, 0) + rng.normal(0.0, 0.5, (m * k_shift, 2)), np.repeat(own, k_shift),
         rng.beta(1.2, 10.0, m * k_shift)),
    ]
    bg_size = np.exp(rng.normal(np.log([1.5, 3.0, 1.5]), 0.4, (n_b, 3)))
    columns.append((np.asarray(ego_xy, dtype=float) + rng.uniform(-roi_half_width, roi_half_width, (n_b, 2)),
                    bg_size[:, 2] / 2, bg_size, rng.uniform(-np.pi, np.pi, n_b), rng.normal(0.0, 1.0, (n_b, 2)),
                    rng.integers(0, len(ALL_CLASSES), n_b), rng.beta(1.0, 14.0, n_b)))
    t_xy, t_z, t_size, t_yaw, t_vel, t_cls, t_score = (np.concatenate(c) for c in zip(*columns))
    if len(t_score) > budget:  # a detector's top-k: the highest-scored candidates
        pick = np.sort(np.argsort(-t_score, kind="stable")[:budget])
        t_xy, t_z, t_size, t_yaw, t_vel, t_cls, t_score = (a[pick] for a in (t_xy, t_z, t_size, t_yaw, t_vel, t_cls,
                                                                              t_score))
    names = [ALL_CLASSES[c] for c in t_cls.tolist()]
    keep = list(boxes) + _boxes(token, t_xy, t_z, t_size, t_yaw, t_vel, names, t_score)
    return [keep[i] for i in rng.permutation(len(keep))]


def ego_positions(table_dir: Path) -> dict[str, tuple[float, float]]:
    """sample_token -> ego (x, y) of its LIDAR_TOP key frame, read from the sample_data and ego_pose tables."""
    poses = {p["token"]: p["translation"] for p in json.loads((table_dir / "ego_pose.json").read_text())}
    out = {}
    for record in json.loads((table_dir / "sample_data.json").read_text()):
        if record.get("is_key_frame") and record["sample_token"] not in out:
            x, y = poses[record["ego_pose_token"]][:2]
            out[record["sample_token"]] = (float(x), float(y))
    return out


def raw_path(clean: Path) -> Path:
    return clean.with_name(f"{clean.stem}_raw{clean.suffix}")


def write_results(path: Path, meta: dict, results) -> None:
    """Stream {"meta": meta, "results": {token: boxes}} to path atomically, one sample at a time
    (results: an iterable of (token, boxes)); a killed write leaves no file."""
    encoder = msgspec.json.Encoder()
    with atomic_open(path) as f:
        f.write(b'{"meta": ' + encoder.encode(meta) + b', "results": {')
        for k, (token, boxes) in enumerate(results):
            f.write((b", " if k else b"") + encoder.encode(token) + b": " + encoder.encode(boxes))
        f.write(b"}}")


def ensure_raw_detections(root: Path, clean: Path, version: str, seed: int, roi_half_width: float,
                          boxes_per_sample: int = RAW_BOXES_PER_SAMPLE) -> Path:
    """The raw file of a generated data root's clean detection file, written on first use."""
    path = raw_path(clean)
    if path.is_file():
        return path
    data = json.loads(clean.read_text())
    ego = ego_positions(Path(root) / version)
    rng = np.random.default_rng([seed, 7_000_003, int.from_bytes(clean.stem.encode()[:8], "little")])
    meta = {**data.get("meta", {}), "detector": "nebp_lightning.data.synthetic (raw, padded)"}
    samples = ((token, pad_sample(token, boxes, ego[token], rng, boxes_per_sample, roi_half_width))
               for token, boxes in data["results"].items())
    write_results(path, meta, samples)
    return path
