"""The nuScenes loader: any nuScenes-format data root, any split, any detector's results JSON.

Everything goes through the official devkit (`nuscenes.NuScenes`), so whatever the devkit's evaluation
accepts is read here the same way. Yields, per scene, the frames (samples) in time order with per-class
detections restricted to the ego region of interest, the tracked annotations, and training labels.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from nebp_lightning.data.classes import TRACKING_CLASSES, tracking_class_of_category
from nebp_lightning.data.detections import load_detections, yaw_of_quaternion
from nebp_lightning.data.frames import ClassDetections, Frame, GroundTruthBox
from nebp_lightning.data.input_stage import InputStage
from nebp_lightning.data.labels import DEVKIT_GATE, label_detections  # the loader's labels; tests import it here
from nebp_lightning.errors import ConfigError, MissingFileError, UserError
from nebp_lightning.progress import stage
from nebp_lightning.utf8 import check_utf8

log = logging.getLogger(__name__)

TABLE_NAMES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
    "scene", "sample", "sample_data", "sample_annotation", "map",
)


class NuScenesFormatError(UserError, ValueError):
    """A data root, split or table entry the loader cannot use; the message names the file and the field."""


def available_splits(dataroot: str | Path, version: str) -> dict[str, list[str]]:
    """Split name -> scene names: the devkit's official splits plus `<dataroot>/<version>/splits.json`."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = dict(create_splits_scenes())
    custom = Path(dataroot) / version / "splits.json"
    if custom.is_file():
        check_utf8(custom, error=NuScenesFormatError)
        try:
            values = json.loads(custom.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise NuScenesFormatError(f"{custom}: not valid JSON: {err}") from err
        if not isinstance(values, dict) or not all(isinstance(v, list) for v in values.values()):
            raise NuScenesFormatError(f"{custom}: expected {{split_name: [scene names]}}")
        splits.update(values)
    return splits


_TABLES: dict[tuple[str, str], object] = {}


def load_tables(dataroot: Path, version: str):
    """The devkit's `NuScenes` of a data root, loaded once per process (every split and the evaluation share
    it; on nuScenes trainval loading takes a minute and gigabytes). Reloaded when a table file changed."""
    from nuscenes import NuScenes

    table_root = Path(dataroot) / version
    stamp = tuple((table_root / f"{t}.json").stat().st_mtime_ns for t in TABLE_NAMES)
    key = (str(Path(dataroot).resolve()), version)
    cached = _TABLES.get(key)
    if cached is not None and cached[0] == stamp:
        return cached[1]
    for table in TABLE_NAMES:  # the devkit's json.load would name neither the file nor the offset
        check_utf8(table_root / f"{table}.json", error=NuScenesFormatError)
    try:
        with stage(f"loading nuScenes tables {table_root}"):
            nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (KeyError, TypeError, json.JSONDecodeError, AssertionError) as err:
        raise NuScenesFormatError(f"{table_root}: the nuScenes devkit cannot read the tables: {err!r}") from err
    _TABLES[key] = (stamp, nusc)
    return nusc


def _restrict_to_roi(dets: ClassDetections, ego_xy: tuple[float, float], half_width: float) -> ClassDetections:
    if len(dets) == 0:
        return dets
    keep = dets.roi_mask(ego_xy, half_width)
    return dets if bool(keep.all()) else dets.select(keep)


class NuScenesSource:
    """One split of a nuScenes-format data set, with the detections of one detector.

    dataroot/version: the devkit's data root and table folder name; split: an official split name
    (`val`, `mini_val`, ...) or one from `<dataroot>/<version>/splits.json`; detections: a detection-results
    JSON (None: frames without detections); roi_half_width: detections outside the square of this half side
    around the ego position are dropped; label_gate: the (gate_min, gate_max) the detections of an annotated split
    are labelled with (data/labels.py).

    Ground-truth velocities are the devkit's `box_velocity` (centred differences); they are NaN for an
    instance annotated in a single sample, as in the devkit.
    """

    def __init__(self, dataroot: str | Path, version: str, split: str, detections: str | Path | None,
                 roi_half_width: float = 54.0, input_stage: InputStage | None = None, progress: bool = True,
                 label_gate: tuple[float, float] = DEVKIT_GATE) -> None:
        self.dataroot = Path(dataroot)
        self.label_gate = tuple(label_gate)
        self.version = version
        self.split = split
        self.roi_half_width = float(roi_half_width)
        if not self.roi_half_width > 0.0:
            raise ConfigError(f"roi_half_width must be positive, got {roi_half_width!r}")
        table_root = self.dataroot / version
        if not self.dataroot.is_dir():
            raise MissingFileError(f"nuScenes data root {self.dataroot} does not exist")
        if not table_root.is_dir():
            raise MissingFileError(f"nuScenes version folder {table_root} does not exist (data.version={version!r})")
        for table in TABLE_NAMES:
            if not (table_root / f"{table}.json").is_file():
                raise MissingFileError(f"nuScenes table file {table_root / (table + '.json')} is missing")

        self.nusc = load_tables(self.dataroot, version)

        splits = available_splits(self.dataroot, version)
        if split not in splits:
            raise NuScenesFormatError(
                f"split {split!r} does not exist for {table_root}; available splits: {sorted(splits)}"
            )
        token_of_scene = {scene["name"]: scene["token"] for scene in self.nusc.scene}
        missing = [name for name in splits[split] if name not in token_of_scene]
        if len(missing) == len(splits[split]):
            raise NuScenesFormatError(
                f"split {split!r}: none of its {len(missing)} scenes is in {table_root / 'scene.json'}"
            )
        if missing:
            log.warning("split %r: %d of its scenes are not in %s and are skipped (first: %s)",
                        split, len(missing), table_root / "scene.json", missing[0])
        self.scene_tokens: list[str] = [token_of_scene[name] for name in splits[split] if name in token_of_scene]

        self.detections_path = Path(detections) if detections is not None else None
        self._detections = None
        if self.detections_path is not None:
            with stage(f"parsing detections {self.detections_path}"):
                self._detections = load_detections(self.detections_path, {s["token"] for s in self.nusc.sample},
                                                   progress=progress)
        self.input_stage = input_stage
        self._raw: dict[str, list[Frame]] = {}
        self._frames: dict[str, list[Frame]] = {}
        self._has_annotations: bool | None = None

    def set_input_stage(self, input_stage: InputStage | None) -> None:
        """Filter every frame's detections through `input_stage` (None: none) from now on (the frames built
        so far are kept when it is the stage they were built with)."""
        if input_stage is not self.input_stage:
            self.input_stage = input_stage
            self._frames = {}

    def __repr__(self) -> str:
        return (f"NuScenesSource({str(self.dataroot)!r}, {self.version!r}, {self.split!r}, "
                f"{str(self.detections_path) if self.detections_path else None!r}, {self.roi_half_width})")

    def scene_sample_tokens(self, scene_token: str) -> list[str]:
        """The sample tokens of one scene in time order."""
        scene = self.nusc.get("scene", scene_token)
        tokens, token = [], scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = self.nusc.get("sample", token)["next"]
        return tokens

    def sample_tokens(self) -> list[str]:
        """Every sample token of the split, scene by scene in time order."""
        return [t for scene in self.scene_tokens for t in self.scene_sample_tokens(scene)]

    @property
    def has_annotations(self) -> bool:
        """Whether the split's samples carry annotations (False for a test split)."""
        if self._has_annotations is None:
            self._has_annotations = any(
                self.nusc.get("sample", t)["anns"] for t in self.sample_tokens()
            )
        return self._has_annotations

    def frames(self, scene_token: str) -> list[Frame]:
        """The frames of one scene in time order, detections through the input stage and labelled when the split
        has annotations (cached after the first call)."""
        if scene_token not in self._frames:
            label = self.has_annotations
            frames = []
            for raw in self.raw_frames(scene_token):
                detections = raw.detections if self.input_stage is None else self.input_stage.apply(raw.detections)
                if label:
                    detections = {name: label_detections(d, raw.ground_truth, name, self.label_gate)
                                  for name, d in detections.items()}
                frames.append(Frame(raw.scene_token, raw.sample_token, raw.timestamp, raw.ego_xy, detections,
                                    raw.ground_truth))
            self._frames[scene_token] = frames
        return self._frames[scene_token]

    def raw_frames(self, scene_token: str) -> list[Frame]:
        """The frames of one scene with the file's detections inside the ROI, unlabelled (before the input
        stage; what the stage's estimation reads)."""
        if scene_token not in self._raw:
            if scene_token not in self.scene_tokens:
                raise KeyError(f"scene token {scene_token!r} is not in split {self.split!r}")
            self._raw[scene_token] = self._load_scene(scene_token)
        return self._raw[scene_token]

    def _ego_xy(self, sample: dict) -> tuple[float, float]:
        lidar = sample["data"].get("LIDAR_TOP")
        if lidar is None:
            raise NuScenesFormatError(
                f"{self.dataroot / self.version / 'sample_data.json'}: sample {sample['token']!r} has no "
                f"LIDAR_TOP sample_data (needed for the ego pose)"
            )
        pose = self.nusc.get("ego_pose", self.nusc.get("sample_data", lidar)["ego_pose_token"])
        return float(pose["translation"][0]), float(pose["translation"][1])

    def _ground_truth(self, sample: dict, instance_index: dict[str, int]) -> list[GroundTruthBox]:
        boxes = []
        for ann_token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            category = self.nusc.get("category", self.nusc.get("instance", ann["instance_token"])["category_token"])
            name = tracking_class_of_category(category["name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] <= 0:
                continue
            index = instance_index.setdefault(ann["instance_token"], len(instance_index))
            velocity = self.nusc.box_velocity(ann_token)
            boxes.append(GroundTruthBox(
                instance=index,
                tracking_name=name,
                xy=(float(ann["translation"][0]), float(ann["translation"][1])),
                velocity=(float(velocity[0]), float(velocity[1])),
                size=tuple(float(s) for s in ann["size"]),
                yaw=float(yaw_of_quaternion(np.asarray(ann["rotation"], dtype=np.float64))),
            ))
        return boxes

    def _load_scene(self, scene_token: str) -> list[Frame]:
        instance_index: dict[str, int] = {}
        frames = []
        for token in self.scene_sample_tokens(scene_token):
            sample = self.nusc.get("sample", token)
            ego_xy = self._ego_xy(sample)
            if self._detections is None:
                detections = {name: ClassDetections.empty() for name in TRACKING_CLASSES}
            elif token not in self._detections:
                raise NuScenesFormatError(
                    f"{self.detections_path}: results: sample token {token!r} of split {self.split!r} is missing"
                )
            else:
                detections = {name: _restrict_to_roi(d, ego_xy, self.roi_half_width)
                              for name, d in self._detections[token].items()}
            frames.append(Frame(scene_token=scene_token, sample_token=token, timestamp=sample["timestamp"] * 1e-6,
                                ego_xy=ego_xy, detections=detections,
                                ground_truth=self._ground_truth(sample, instance_index)))
        return frames
