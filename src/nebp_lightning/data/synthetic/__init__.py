"""The embedded synthetic nuScenes world: the default data of every command.

`ensure_dataset(config)` returns a complete nuScenes-format data root, generated on first use into a
cache folder (`default_data_root`) and reused afterwards. Layout of a data root:

    root/<version>/*.json          the 13 nuScenes tables
    root/<version>/splits.json     {TRAIN_SPLIT: [scene names], VAL_SPLIT: [...], TEST_SPLIT: [...]}
                                   (names "synth-0000", ...)
    root/maps/synthetic-world.png  0-byte map file (the devkit needs it to exist)
    root/detections/train.json     detection results of the train scenes (official submission format)
    root/detections/val.json       the same for the val scenes
    root/detections/test.json      the same for the held-out test scenes
    root/detections/*_raw.json     the same padded to 500 boxes per sample, as a real detector's file
                                   (`data.raw_detections`; written on first use)
    root/bev/world.npz             per-sample emitters and appearance signatures for SyntheticBev
    root/samples/LIDAR_TOP/*.pcd.bin  the LIDAR_TOP sweeps, with write_sweeps only (synthetic/lidar.py)
    root/synthetic_config.json     the SyntheticConfig that generated the root (written last)

The split names are TRAIN_SPLIT = "synth_train", VAL_SPLIT = "synth_val" and TEST_SPLIT = "synth_test", not
"train" / "val" / "test": the devkit maps those names to the official scene lists and demands a version ending
in "trainval". Scene indices run train, then val, then test, and scene i is simulated from the random stream
(seed, i): adding test scenes leaves the train and val scenes (and their BEV signatures) unchanged.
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
from nebp_lightning.errors import ConfigError

__all__ = ["GENERATOR_VERSION", "TRAIN_SPLIT", "VAL_SPLIT", "TEST_SPLIT", "SyntheticConfig", "generate", "default_data_root",
           "ensure_dataset", "detections_path", "split_of"]

GENERATOR_VERSION = 1
TRAIN_SPLIT = "synth_train"
VAL_SPLIT = "synth_val"
TEST_SPLIT = "synth_test"
CONFIG_FILE = "synthetic_config.json"
_DETECTION_FILES = {TRAIN_SPLIT: "train.json", VAL_SPLIT: "val.json", TEST_SPLIT: "test.json"}


def detections_path(root: str | Path, split: str, raw: bool = False) -> Path:
    """The detection results JSON of TRAIN_SPLIT, VAL_SPLIT or TEST_SPLIT in a generated data root. raw: the
    same detections padded to 500 boxes per sample with a low-score tail, as a real detector writes them
    (`data.raw_detections`, generated on first use as `detections/<split>_raw.json`)."""
    if split not in _DETECTION_FILES:
        raise ConfigError(f"synthetic data root {root}: no detections for split {split!r}; "
                          f"splits are {sorted(_DETECTION_FILES)}")
    clean = Path(root) / "detections" / _DETECTION_FILES[split]
    if not raw:
        return clean
    from nebp_lightning.data.synthetic.raw import ensure_raw_detections

    config = SyntheticConfig.from_dict(_read_marker(Path(root)) or {}, where=str(Path(root) / CONFIG_FILE))
    return ensure_raw_detections(Path(root), clean, config.version, config.seed, config.roi_half_width)


def split_of(config: SyntheticConfig, scene_index: int) -> str:
    """The split of scene `scene_index` (`scene_plan`): train first, then val, then test; with split_streams
    the thousands digit is the split."""
    if config.split_streams:
        return (TRAIN_SPLIT, VAL_SPLIT, TEST_SPLIT)[scene_index // 1000]
    if scene_index < config.num_train_scenes:
        return TRAIN_SPLIT
    return VAL_SPLIT if scene_index < config.num_train_scenes + config.num_val_scenes else TEST_SPLIT


_SPLIT_CODE = {TRAIN_SPLIT: 0, VAL_SPLIT: 1, TEST_SPLIT: 2}


def scene_plan(config: SyntheticConfig) -> list[tuple[int, str, list[int]]]:
    """(scene index, split, random stream) of every scene, train first, then val, then test
    (SyntheticConfig.split_streams: one stream sequence for the world, or one per split)."""
    counts = [(TRAIN_SPLIT, config.num_train_scenes), (VAL_SPLIT, config.num_val_scenes),
              (TEST_SPLIT, config.num_test_scenes)]
    plan, index = [], 0
    for split, count in counts:
        for position in range(count):
            if config.split_streams:  # scene names too are per split: synth-1000 is val's first scene
                plan.append((1000 * _SPLIT_CODE[split] + position, split,
                             [config.seed, 2_000_000 + _SPLIT_CODE[split], position]))
            else:
                plan.append((index, split, [config.seed, index]))
            index += 1
    return plan


def signature_streams(config: SyntheticConfig, instances: dict[str, int]) -> list[tuple[int, np.random.Generator]]:
    """The BEV signature blocks, in instance order (train, val, test): the train and val instances share the
    stream (seed, 1_000_003) and the test instances have (seed, 1_000_004); with split_streams val has its own,
    (seed, 1_000_005)."""
    held_in = instances[TRAIN_SPLIT] + instances[VAL_SPLIT]
    if config.split_streams:
        return [(instances[TRAIN_SPLIT], np.random.default_rng([config.seed, 1_000_003])),
                (instances[VAL_SPLIT], np.random.default_rng([config.seed, 1_000_005])),
                (instances[TEST_SPLIT], np.random.default_rng([config.seed, 1_000_004]))]
    return [(held_in, np.random.default_rng([config.seed, 1_000_003])),
            (instances[TEST_SPLIT], np.random.default_rng([config.seed, 1_000_004]))]


def generate(root: str | Path, config: SyntheticConfig) -> Path:
    """Write a complete data root for `config` into root (created if missing) and return it.

    Every scene is simulated from its own random stream (`scene_plan`), so scenes do not depend on each other;
    the BEV signatures come in blocks per split (`signature_streams`), so the test scenes change nothing in the
    train and val scenes (and, with split_streams, no split changes another).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    writer = DataRootWriter(config)
    next_instance = 0
    instances = {TRAIN_SPLIT: 0, VAL_SPLIT: 0, TEST_SPLIT: 0}  # instances per split
    for index, split, stream in scene_plan(config):
        rng = np.random.default_rng(stream)
        world = simulate_scene(config, rng)
        lidar, radar = point_counts(world, rng)
        ids = np.arange(next_instance, next_instance + len(world.classes))
        next_instance += len(world.classes)
        instances[split] += len(world.classes)
        detections, emitters = simulate_detections(world, lidar, ids, config, rng)
        writer.add_scene(index, split, world, lidar, radar, detections, emitters, rng)
    for split in _DETECTION_FILES:  # an empty split still gets its entry and an empty results file
        writer.splits.setdefault(split, [])
        writer.results.setdefault(split, {})
    writer.write(root, _DETECTION_FILES, signature_streams(config, instances))
    marker = config.to_dict()
    if not config.write_sweeps:  # the default: the marker of a root generated before the field existed
        del marker["write_sweeps"]
    # The marker is written last: a root without it is incomplete.
    (root / CONFIG_FILE).write_text(json.dumps(marker, indent=1, sort_keys=True))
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
        raise ConfigError(f"{marker}: not valid JSON ({err}); delete {root} to regenerate") from err


def ensure_dataset(config: SyntheticConfig | None = None, root: str | Path | None = None) -> Path:
    """The data root for config: reused if it exists, otherwise generated atomically (temp dir + rename).

    A root that exists but was generated from another config raises ValueError naming the field that differs.
    """
    config = config or SyntheticConfig()
    root = Path(root) if root is not None else default_data_root(config)
    stored = _read_marker(root)
    if stored is None and root.exists() and any(root.iterdir()):
        raise ConfigError(f"{root} exists, is not empty and has no {CONFIG_FILE}: not a synthetic data root")
    if stored is None:
        root.parent.mkdir(parents=True, exist_ok=True)
        print(f"Generating the synthetic nuScenes data set "
              f"({config.num_train_scenes}+{config.num_val_scenes}+{config.num_test_scenes} scenes) into {root}",
              flush=True)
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
    stored = {**SyntheticConfig().to_dict(), **stored}  # a field added since the root was written: its default
    differing = sorted(k for k, v in config.to_dict().items() if stored.get(k) != v)
    if differing:
        raise ConfigError(f"{root / CONFIG_FILE}: data root was generated with another config "
                          f"(fields {differing} differ); use another root or delete it")
    return root
