"""The embedded synthetic nuScenes world: the default data of every command.

`ensure_dataset(config)` returns a complete nuScenes-format data root, generated on first use into a
cache folder (`default_data_root`) and reused afterwards. Layout of a data root:

    root/<version>/*.json          the 13 nuScenes tables
    root/<version>/splits.json     {TRAIN_SPLIT: [scene names], VAL_SPLIT: [...]} (names "synth-0000", ...)
    root/maps/synthetic-world.png  0-byte map file (the devkit needs it to exist)
    root/detections/train.json     detection results of the train scenes (official submission format)
    root/detections/val.json       the same for the val scenes
    root/detections/*_raw.json     the same padded to 500 boxes per sample, as a real detector's file
                                   (`synthetic.raw`; written on first use)
    root/bev/world.npz             per-sample emitters and appearance signatures for SyntheticBev
    root/synthetic_config.json     the SyntheticConfig that generated the root (written last)

The split names are TRAIN_SPLIT = "synth_train" and VAL_SPLIT = "synth_val", not "train" / "val": the
devkit maps those two names to the official scene lists and demands a version ending in "trainval".
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from nebp_lightning.data.synthetic.config import SyntheticConfig
from nebp_lightning.data.synthetic.detector import simulate_detections
from nebp_lightning.data.synthetic.world import point_counts, simulate_scene
from nebp_lightning.data.synthetic.writer import DataRootWriter

__all__ = ["GENERATOR_VERSION", "TRAIN_SPLIT", "VAL_SPLIT", "SyntheticConfig", "generate", "default_data_root",
           "ensure_dataset", "detections_path", "split_of"]

GENERATOR_VERSION = 1
TRAIN_SPLIT = "synth_train"
VAL_SPLIT = "synth_val"
CONFIG_FILE = "synthetic_config.json"
_DETECTION_FILES = {TRAIN_SPLIT: "train.json", VAL_SPLIT: "val.json"}


def detections_path(root: str | Path, split: str, raw: bool = False) -> Path:
    """The detection results JSON of a split of a generated data root. raw: the same detections padded to
    500 boxes per sample with a low-score tail, as a real detector writes them (`synthetic.raw`, generated
    on first use as `detections/<split>_raw.json`)."""
    if split not in _DETECTION_FILES:
        raise KeyError(f"synthetic data root {root}: no detections for split {split!r}; "
                       f"splits are {sorted(_DETECTION_FILES)}")
    clean = Path(root) / "detections" / _DETECTION_FILES[split]
    if not raw:
        return clean
    from nebp_lightning.data.synthetic.raw import ensure_raw_detections

    config = SyntheticConfig.from_dict(_read_marker(Path(root)) or {}, where=str(Path(root) / CONFIG_FILE))
    return ensure_raw_detections(Path(root), clean, config.version, config.seed, config.roi_half_width)


def split_of(config: SyntheticConfig, scene_index: int) -> str:
    return TRAIN_SPLIT if scene_index < config.num_train_scenes else VAL_SPLIT


def generate(root: str | Path, config: SyntheticConfig) -> Path:
    """Write a complete data root for `config` into root (created if missing) and return it.

    Scene i is simulated from the random stream (seed, i), so scenes do not depend on each other.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    writer = DataRootWriter(config)
    next_instance = 0
    for index in range(config.num_train_scenes + config.num_val_scenes):
        rng = np.random.default_rng([config.seed, index])
        world = simulate_scene(config, rng)
        lidar, radar = point_counts(world, rng)
        ids = np.arange(next_instance, next_instance + len(world.classes))
        next_instance += len(world.classes)
        detections, emitters = simulate_detections(world, lidar, ids, config, rng)
        writer.add_scene(index, split_of(config, index), world, lidar, radar, detections, emitters, rng)
    for split in (TRAIN_SPLIT, VAL_SPLIT):  # an empty split still gets its entry and an empty results file
        writer.splits.setdefault(split, [])
        writer.results.setdefault(split, {})
    writer.write(root, _DETECTION_FILES, next_instance, np.random.default_rng([config.seed, 1_000_003]))
    # The marker is written last: a root without it is incomplete.
    (root / CONFIG_FILE).write_text(json.dumps(config.to_dict(), indent=1, sort_keys=True))
    return root


def _repo_or_cwd() -> Path:
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "pyproject.toml").is_file() and (parent / "src" / "nebp_lightning").is_dir():
            return parent
    return Path.cwd()


def default_data_root(config: SyntheticConfig | None = None) -> Path:
    """<cache>/<config.short_hash()>, <cache> = $NEBP_DATA_CACHE or <repo or cwd>/.cache/synthetic."""
    config = config or SyntheticConfig()
    cache = os.environ.get("NEBP_DATA_CACHE")
    base = Path(cache) if cache else _repo_or_cwd() / ".cache" / "synthetic"
    return base / config.short_hash()


def _read_marker(root: Path) -> dict | None:
    marker = root / CONFIG_FILE
    if not marker.is_file():
        return None
    try:
        return json.loads(marker.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{marker}: not valid JSON ({err}); delete {root} to regenerate") from err


def ensure_dataset(config: SyntheticConfig | None = None, root: str | Path | None = None) -> Path:
    """The data root for config: reused if it exists, otherwise generated atomically (temp dir + rename).

    A root that exists but was generated from another config raises ValueError naming the field that differs.
    """
    config = config or SyntheticConfig()
    root = Path(root) if root is not None else default_data_root(config)
    stored = _read_marker(root)
    if stored is None and root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists, is not empty and has no {CONFIG_FILE}: not a synthetic data root")
    if stored is None:
        root.parent.mkdir(parents=True, exist_ok=True)
        print(f"Generating the synthetic nuScenes data set "
              f"({config.num_train_scenes}+{config.num_val_scenes} scenes) into {root}", flush=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
        try:
            generate(tmp, config)
            if root.exists():
                root.rmdir()  # empty (checked above); fails loudly if another process filled it meanwhile
            os.rename(tmp, root)
        except OSError:
            if _read_marker(root) is None:
                raise
            # Another process finished the same data set first: use it.
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        stored = _read_marker(root)
    differing = sorted(k for k, v in config.to_dict().items() if stored.get(k) != v)
    if differing:
        raise ValueError(f"{root / CONFIG_FILE}: data root was generated with another config "
                         f"(fields {differing} differ); use another root or delete it")
    return root
