"""The LightningDataModule: scene windows for training, whole scenes for validation.

Training follows NEBP: one scene at a time, frame by frame, the tracker state carried from one window to
the next (and detached in between, truncated backpropagation). A training step gets one `SceneWindow` of
`window_length` consecutive frames; the windows of a scene come in time order, the scenes in a random
order drawn from (seed, epoch). Under DDP every rank gets whole scenes and the same number of steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from nebp_lightning.data.frames import Frame
from nebp_lightning.data.input_stage import InputStage
from nebp_lightning.data.labels import label_gate as label_gate_of
from nebp_lightning.data.resolve import resolve_data
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.errors import ConfigError


@dataclass
class SceneWindow:
    """Consecutive frames of one scene. is_first: the window starts the scene (reset the tracker state);
    is_last: it ends the scene."""

    scene_token: str
    window_index: int
    is_first: bool
    frames: list[Frame]
    is_last: bool = False


def _identity(item: Any) -> Any:
    return item


def scene_windows(num_frames: int, window_length: int | None) -> list[tuple[int, int]]:
    """(start, stop) frame ranges of the windows of a scene; the last one may be shorter."""
    step = window_length or num_frames
    return [(start, min(start + step, num_frames)) for start in range(0, num_frames, step)]


def assign_scenes(window_counts: list[int], world_size: int) -> list[list[int]]:
    """Scene indices per rank: each scene, in the given order, goes to the rank with the fewest windows."""
    loads = [0] * world_size
    ranks: list[list[int]] = [[] for _ in range(world_size)]
    for index, count in enumerate(window_counts):
        rank = int(np.argmin(loads))
        ranks[rank].append(index)
        loads[rank] += count
    return ranks


class SceneWindowDataset(IterableDataset):
    """The windows of a NuScenesSource's scenes for one rank; see the module docstring.

    shuffle: scenes in the (seed, epoch) random order, else in split order; equalize: cut every rank to
    the smallest rank's number of windows (training under DDP needs equal steps per rank).
    With DataLoader workers, worker w yields items w, w + n, ..., which the DataLoader's round robin puts
    back in order.
    """

    def __init__(self, source: NuScenesSource, window_length: int | None, seed: int = 0, rank: int = 0,
                 world_size: int = 1, shuffle: bool = True, equalize: bool = True) -> None:
        super().__init__()
        if window_length is not None and (int(window_length) != window_length or window_length < 0):
            raise ConfigError(f"window_length must be a non-negative integer (0 or None: whole scenes), "
                              f"got {window_length!r}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, {world_size})")
        self.source = source
        self.window_length = int(window_length) if window_length else None
        self.seed, self.rank, self.world_size = int(seed), int(rank), int(world_size)
        self.shuffle, self.equalize = shuffle, equalize
        self.epoch = 0
        self._scene_lengths = [len(source.scene_sample_tokens(s)) for s in source.scene_tokens]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def items(self) -> list[tuple[str, int, int, int, bool]]:
        """(scene_token, window_index, start, stop, is_last) of this rank's windows in the current epoch."""
        order = np.arange(len(self._scene_lengths))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(order)
        windows = [scene_windows(self._scene_lengths[i], self.window_length) for i in order]
        per_rank = assign_scenes([len(w) for w in windows], self.world_size)
        items = [
            [(self.source.scene_tokens[order[i]], w, start, stop, w == len(windows[i]) - 1)
             for i in scenes for w, (start, stop) in enumerate(windows[i])]
            for scenes in per_rank
        ]
        mine = items[self.rank]
        if self.equalize:
            mine = mine[:min(len(r) for r in items)]
        return mine

    def __len__(self) -> int:
        return len(self.items())

    def __iter__(self) -> Iterator[SceneWindow]:
        worker = get_worker_info()
        num_workers, worker_id = (worker.num_workers, worker.id) if worker is not None else (1, 0)
        for k, (scene, w, start, stop, is_last) in enumerate(self.items()):
            if k % num_workers == worker_id:
                yield SceneWindow(scene_token=scene, window_index=w, is_first=w == 0,
                                  frames=self.source.frames(scene)[start:stop], is_last=is_last)


class _EpochDataLoader(DataLoader):
    """Sets the dataset's epoch in the main process before every pass, so that workers see it too."""

    def __init__(self, dataset: SceneWindowDataset, first_epoch: int = 0, **kwargs: Any) -> None:
        super().__init__(dataset, **kwargs)
        self._next_epoch = first_epoch

    def __iter__(self):
        self.dataset.set_epoch(self._next_epoch)
        self._next_epoch += 1
        return super().__iter__()


class SceneWindowDataModule(LightningDataModule):
    """Scene windows of any nuScenes-format data set, or of the embedded synthetic one by default.

    With kind "synthetic" (the default when dataroot is None) the synthetic data set of `synthetic` (a
    SyntheticConfig, a mapping of its fields, or None for the default) is generated on first use
    (`ensure_dataset`, at dataroot or synthetic_root or the cache) and split/detections default to its
    validation split, train_split/train_detections to its training split. Otherwise split (+ detections) name the evaluated split and train_split +
    train_detections the training split (needed for training and for parameter estimation); test_split +
    test_detections the held-out split (`test_source`) on which train.py reports the selected checkpoint.
    window_length: frames per training window (0/None: whole scenes). shard_val: split the validation
    scenes across DDP ranks (default: every rank gets every scene). label_gate: devkit | reference, the gate
    the detections and the PO identities are labelled with (data/labels.py). bev is kept as given (the BEV source
    of the data config, for the code that builds the BEV features), so a Hydra `data` node can be passed
    as keyword arguments.
    """

    def __init__(self, dataroot: str | Path | None = None, version: str | None = None, split: str | None = None,
                 detections: str | Path | None = None, train_split: str | None = None,
                 train_detections: str | Path | None = None, window_length: int | None = 10, seed: int = 0,
                 roi_half_width: float = 54.0, num_workers: int = 0, synthetic: Any = None,
                 synthetic_root: str | Path | None = None, shard_val: bool = False, kind: str | None = None,
                 bev: str | None = None, raw_detections: bool = False, test_split: str | None = None,
                 test_detections: str | Path | None = None, label_gate: str = "devkit") -> None:
        super().__init__()
        self.label_gate = label_gate_of(label_gate)
        kind = kind or ("synthetic" if dataroot is None else "nuscenes")
        if kind not in ("synthetic", "nuscenes"):
            raise ConfigError(f"data.kind must be 'synthetic' or 'nuscenes', got {kind!r}")
        if kind == "nuscenes" and dataroot is None:
            raise ConfigError("data.kind=nuscenes needs data.dataroot")
        self.kind, self.bev = kind, bev
        self.dataroot, self.version = dataroot, version
        self.split, self.detections = split, detections
        self.train_split, self.train_detections = train_split, train_detections
        self.test_split, self.test_detections = test_split, test_detections
        self.window_length, self.seed = window_length, int(seed)
        self.roi_half_width, self.num_workers = float(roi_half_width), int(num_workers)
        self.synthetic, self.synthetic_root, self.shard_val = synthetic, synthetic_root, shard_val
        self.raw_detections = bool(raw_detections)
        self._resolved = False
        self._train_source: NuScenesSource | None = None
        self._val_source: NuScenesSource | None = None
        self.input_stage: InputStage | None = None

    def set_input_stage(self, input_stage: InputStage | None) -> None:
        """Filter the detections of every split through `input_stage` (data/input_stage.py) from now on."""
        self.input_stage = input_stage
        for source in (self._train_source, self._val_source):
            if source is not None:
                source.set_input_stage(input_stage)

    def _resolve(self) -> None:
        """Fill dataroot, version, splits and detection paths (generating the synthetic data if needed)."""
        if self._resolved:
            return
        paths = resolve_data(dict(
            kind=self.kind, dataroot=self.dataroot or self.synthetic_root, version=self.version, split=self.split,
            detections=self.detections, train_split=self.train_split, train_detections=self.train_detections,
            synthetic=self.synthetic, bev=self.bev, roi_half_width=self.roi_half_width,
            raw_detections=self.raw_detections, test_split=self.test_split, test_detections=self.test_detections))
        self.dataroot, self.version, self.split = paths.dataroot, paths.version, paths.split
        self.detections, self.train_split, self.train_detections = (paths.detections, paths.train_split,
                                                                    paths.train_detections)
        self.test_split, self.test_detections = paths.test_split, paths.test_detections
        self._resolved = True

    def prepare_data(self) -> None:
        self._resolve()

    def setup(self, stage: str | None = None) -> None:
        self._resolve()

    @property
    def val_source(self) -> NuScenesSource:
        """The evaluated split (data.split with data.detections)."""
        if self._val_source is None:
            self._resolve()
            self._val_source = NuScenesSource(self.dataroot, self.version, self.split, self.detections,
                                              self.roi_half_width, self.input_stage, label_gate=self.label_gate)
        return self._val_source

    @property
    def train_source(self) -> NuScenesSource | None:
        """The training split (data.train_split with data.train_detections), or None when not given."""
        if self._train_source is None:
            self._resolve()
            if self.train_split is None or self.train_detections is None:
                return None
            self._train_source = NuScenesSource(self.dataroot, self.version, self.train_split,
                                                self.train_detections, self.roi_half_width, self.input_stage,
                                                label_gate=self.label_gate)
        return self._train_source

    @property
    def test_source(self) -> NuScenesSource | None:
        """The held-out test split (data.test_split with data.test_detections), or None when not given."""
        self._resolve()
        if self.test_split is None:
            return None
        return NuScenesSource(self.dataroot, self.version, self.test_split, self.test_detections, self.roi_half_width,
                              self.input_stage, label_gate=self.label_gate)

    @property
    def has_annotations(self) -> bool:
        """Whether the evaluated split has annotations (metrics can be computed)."""
        return self.val_source.has_annotations

    def _rank_and_world_size(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            return int(trainer.global_rank), int(trainer.world_size)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _loader(self, dataset: SceneWindowDataset, first_epoch: int = 0) -> DataLoader:
        return _EpochDataLoader(dataset, first_epoch=first_epoch, batch_size=None, collate_fn=_identity,
                                num_workers=self.num_workers)

    def train_dataloader(self) -> DataLoader:
        source = self.train_source
        if source is None:
            raise ConfigError("training needs data.train_split and data.train_detections")
        if not source.has_annotations:
            raise ConfigError(f"data.train_split={self.train_split!r} has no annotations: cannot train on it")
        rank, world_size = self._rank_and_world_size()
        trainer = getattr(self, "trainer", None)
        dataset = SceneWindowDataset(source, self.window_length, self.seed, rank, world_size)
        return self._loader(dataset, first_epoch=int(trainer.current_epoch) if trainer is not None else 0)

    def val_dataloader(self) -> DataLoader:
        rank, world_size = self._rank_and_world_size() if self.shard_val else (0, 1)
        if world_size > len(self.val_source.scene_tokens):
            raise ConfigError(f"validation split {self.split!r} has {len(self.val_source.scene_tokens)} scene(s) "
                              f"for {world_size} DDP ranks: each rank validates whole scenes, so give at least "
                              f"{world_size} scenes (or data.shard_val=false)")
        dataset = SceneWindowDataset(self.val_source, None, self.seed, rank, world_size, shuffle=False,
                                     equalize=False)
        return self._loader(dataset)

    def test_dataloader(self) -> DataLoader:
        return self.val_dataloader()
