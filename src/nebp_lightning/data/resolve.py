"""Resolve a data config (Hydra `data` group) to concrete paths: the synthetic default or a nuScenes root."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from nebp_lightning.errors import ConfigError


@dataclass(frozen=True)
class DataPaths:
    """Where one data set lives: the split to track/validate and, optionally, a split to learn from and a
    held-out test split (reported for the checkpoint selected on `split`)."""

    dataroot: Path
    version: str
    split: str
    detections: Path
    train_split: str | None
    train_detections: Path | None
    bev: str | None
    roi_half_width: float
    test_split: str | None = None
    test_detections: Path | None = None
    label_gate: tuple[float, float] = (2.0, 2.0)  # data.label_gate resolved (data/labels.py:LABEL_GATES)


def _synthetic_config(values):
    from nebp_lightning.data.synthetic import SyntheticConfig

    if isinstance(values, SyntheticConfig):
        return values
    if values is not None and not isinstance(values, Mapping):
        raise ConfigError(f"data.synthetic must be a SyntheticConfig or a mapping, got {type(values).__name__}")
    return SyntheticConfig.from_dict(dict(values or {}), where="data.synthetic")


def _label_gate(cfg: Mapping[str, Any]) -> tuple[float, float]:
    from nebp_lightning.data.labels import label_gate

    return label_gate(cfg.get("label_gate") or "devkit")


def resolve_data(cfg: Mapping[str, Any]) -> DataPaths:
    """Concrete paths for `cfg` (a plain mapping of the data config).

    kind=synthetic: the cached embedded data set (generated on first use) unless `dataroot` is given;
    detections default to the generated ones of each split (`raw_detections`: the raw detector files,
    500 boxes per sample). kind=nuscenes: every path must be given.
    `test_split` (null: none) is the held-out split train.py reports the selected checkpoint on; `label_gate`
    (devkit | reference) the gate the detections are labelled with.
    """
    kind = cfg.get("kind", "nuscenes")
    missing = [k for k in ("version", "split") if cfg.get(k) in (None, "???")]
    if kind == "synthetic":
        from nebp_lightning.data.synthetic import TRAIN_SPLIT, VAL_SPLIT, detections_path, ensure_dataset

        config = _synthetic_config(cfg.get("synthetic"))
        root = ensure_dataset(config, cfg.get("dataroot"))
        version = cfg.get("version") or config.version
        split = cfg.get("split") or VAL_SPLIT
        raw = bool(cfg.get("raw_detections", False))
        detections = Path(cfg["detections"]) if cfg.get("detections") else detections_path(root, split, raw)
        train_split = cfg.get("train_split") or TRAIN_SPLIT
        train_detections = cfg.get("train_detections")
        if not train_detections:
            train_detections = detections_path(root, train_split, raw)
        test_split = cfg.get("test_split") or None
        test_detections = cfg.get("test_detections") or (detections_path(root, test_split, raw) if test_split
                                                         else None)
        return DataPaths(root, version, split, detections, train_split,
                         Path(train_detections) if train_detections else None, cfg.get("bev", "synthetic"),
                         float(cfg.get("roi_half_width", 54.0)), test_split,
                         Path(test_detections) if test_detections else None, _label_gate(cfg))
    if kind != "nuscenes":
        raise ConfigError(f"data.kind must be 'synthetic' or 'nuscenes', got {kind!r}")
    missing += [k for k in ("dataroot", "detections") if cfg.get(k) in (None, "???")]
    if missing:
        raise ConfigError(f"data=nuscenes needs {', '.join('data.' + k for k in missing)} "
                          f"(e.g. data.dataroot=/data/nuscenes data.version=v1.0-trainval data.split=val "
                          f"data.detections=results_val.json; the environment variable NUSCENES_DATAROOT "
                          f"sets data.dataroot for every command)")
    train_split, train_detections = cfg.get("train_split"), cfg.get("train_detections")
    if bool(train_split) != bool(train_detections):
        raise ConfigError("data.train_split and data.train_detections go together: give both or neither")
    test_split, test_detections = cfg.get("test_split"), cfg.get("test_detections")
    if bool(test_split) != bool(test_detections):
        raise ConfigError("data.test_split and data.test_detections go together: give both or neither")
    return DataPaths(Path(cfg["dataroot"]), cfg["version"], cfg["split"], Path(cfg["detections"]), train_split,
                     Path(train_detections) if train_detections else None, cfg.get("bev"),
                     float(cfg.get("roi_half_width", 54.0)), test_split or None,
                     Path(test_detections) if test_detections else None, _label_gate(cfg))
