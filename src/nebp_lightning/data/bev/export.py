"""From a detector's backbone to a BEV feature store: run a torch module on every LiDAR sweep of a split.

The module is the frozen backbone and head of the user's detector behind one interface: called on a sample's
LIDAR_TOP sweep, points [N, 5] float32 (x, y, z, intensity, ring index; with `sweeps` > 1 the fifth column is
the time lag in seconds, as mmdetection3d and OpenPCDet feed multi-sweep detectors) in the sensor frame, it
returns (feature_map [C_s, H, W], heat_map [C_h, H, W]) on the sensor-frame grid of its `MapGeometry`: cell
[i, j] centred at origin + (j, i) * resolution, column j along the sensor's x axis, row i along its y axis.
`export` walks the splits' samples in scene order, runs the module under `torch.inference_mode()` on one
sample at a time, turns the grid into global coordinates with the sample's calibrated_sensor and ego_pose
(the map's origin and yaw in the MapBev convention, `maps.py`) and adds the maps to a `BevStoreWriter`,
which keeps what the networks can read around the detections that pass the input stage.
`docs/real-data.md` says which modules of mmdetection3d and OpenPCDet give the two maps.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from nebp_lightning.data.bev.positions import detection_positions
from nebp_lightning.data.bev.source import BevMapError
from nebp_lightning.data.bev.store_writer import BevStoreWriter
from nebp_lightning.errors import ConfigError, MissingFileError
from nebp_lightning.progress import bar


@dataclass(frozen=True)
class MapGeometry:
    """The module's BEV grid in the sensor frame: resolution (m per cell) and origin, the sensor-frame (x, y)
    of the centre of cell [0, 0] (module docstring for the axes)."""

    resolution: float
    origin: tuple[float, float]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ConfigError(f"BEV map resolution must be a positive number, got {self.resolution!r}")
        if len(self.origin) != 2 or not all(math.isfinite(v) for v in self.origin):
            raise ConfigError(f"BEV map origin must be 2 finite numbers (sensor-frame x, y), got {self.origin!r}")


def module_geometry(module: nn.Module, resolution: float | None = None,
                    origin: tuple[float, float] | None = None) -> MapGeometry:
    """The grid of `module`: the arguments where given, else its `resolution` and `origin` attributes."""
    resolution = resolution if resolution is not None else getattr(module, "resolution", None)
    origin = origin if origin is not None else getattr(module, "origin", None)
    missing = [name for name, value in (("resolution", resolution), ("origin", origin)) if value is None]
    if missing:
        raise ConfigError(f"backbone {type(module).__name__} declares no map {' and no '.join(missing)}: give "
                          f"{' and '.join('--' + m for m in missing)} (resolution = voxel size x output stride, "
                          f"origin = the point cloud range's min corner + resolution / 2)")
    return MapGeometry(float(resolution), (float(origin[0]), float(origin[1])))


def load_backbone(spec: str, checkpoint: str | Path | None = None) -> nn.Module:
    """`pkg.module:factory` called without arguments, its state dict loaded from checkpoint (a file of
    `torch.save(module.state_dict())`, or a dict with it under "state_dict"), in eval mode."""
    module_name, _, attribute = spec.partition(":")
    if not module_name or not attribute:
        raise ConfigError(f"--backbone {spec!r}: expected pkg.module:factory")
    try:
        factory = getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"--backbone {spec!r}: cannot import it ({err})") from err
    if not callable(factory):
        raise ConfigError(f"--backbone {spec!r}: {attribute} is a {type(factory).__name__}, not a function")
    module = factory()
    if not isinstance(module, nn.Module):
        raise ConfigError(f"--backbone {spec!r} returned a {type(module).__name__}, not a torch.nn.Module")
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.is_file():
            raise MissingFileError(f"backbone checkpoint {path} does not exist")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # pickle, zip and torch errors alike: not a file torch.save wrote
            raise ConfigError(f"backbone checkpoint {path} cannot be read as a state dict ({err})") from err
        state = state.get("state_dict", state) if isinstance(state, dict) else state
        try:
            module.load_state_dict(state)
        except (RuntimeError, TypeError) as err:
            raise ConfigError(f"backbone checkpoint {path} does not fit {spec}: {err}") from err
    return module.eval()


def _rotation(quaternion) -> np.ndarray:
    from pyquaternion import Quaternion

    return Quaternion(quaternion).rotation_matrix


def sensor_pose(nusc, sample_data: dict) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], t [3]) with p_global = R p_sensor + t for a sample_data record."""
    cs = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sample_data["ego_pose_token"])
    r_pose = _rotation(pose["rotation"])
    return r_pose @ _rotation(cs["rotation"]), r_pose @ np.asarray(cs["translation"]) + np.asarray(pose["translation"])


def global_geometry(geometry: MapGeometry, rotation: np.ndarray, translation: np.ndarray
                    ) -> tuple[np.ndarray, float]:
    """(origin [2], yaw) of the sensor-frame grid in global coordinates: the global (x, y) of cell [0, 0]'s
    centre and the heading of the sensor's x axis (the column direction). The sensor's roll and pitch (a
    fraction of a degree on nuScenes) are dropped: the map is taken as lying in the global xy plane."""
    origin = rotation @ np.array([*geometry.origin, 0.0]) + translation
    return origin[:2].astype(np.float64), float(math.atan2(rotation[1, 0], rotation[0, 0]))


def _read_points(path: Path, sample_token: str) -> np.ndarray:
    if not path.is_file():
        raise MissingFileError(f"sample {sample_token}: LIDAR_TOP sweep {path} does not exist")
    scan = np.fromfile(path, dtype=np.float32)
    if scan.size % 5:
        raise BevMapError(f"sample {sample_token}: {path} holds {scan.size} float32 values, not a multiple of 5 "
                          f"(the nuScenes .pcd.bin layout: x, y, z, intensity, ring index)")
    return scan.reshape(-1, 5)


def sweep_path(nusc, dataroot: str | Path, sample_token: str) -> Path:
    """The LIDAR_TOP key-frame file of a sample (a BevMapError for a sample without one)."""
    sample = nusc.get("sample", sample_token)
    if "LIDAR_TOP" not in sample["data"]:
        raise BevMapError(f"sample {sample_token} has no LIDAR_TOP sample_data")
    return Path(dataroot) / nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["filename"]


def check_sweeps(sources: Iterable) -> None:
    """Every sample's key-frame sweep exists (before hours of backbone time are spent on the others)."""
    for source in sources:
        for token in source.sample_tokens():
            path = sweep_path(source.nusc, source.dataroot, token)
            if not path.is_file():
                raise MissingFileError(f"sample {token}: LIDAR_TOP sweep {path} does not exist")


def load_sweep(nusc, dataroot: str | Path, sample_token: str, sweeps: int = 1) -> np.ndarray:
    """[N, 5] float32 points of a sample's LIDAR_TOP key frame in its sensor frame. sweeps > 1: also the
    sweeps-1 sample_data before it (following `prev`, as far as the log goes) moved into the key frame's
    sensor frame, and the fifth column is the time lag to the key frame in seconds (0 for its own points)."""
    points = _read_points(sweep_path(nusc, dataroot, sample_token), sample_token)
    if sweeps <= 1:
        return points
    key = nusc.get("sample_data", nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
    rotation, translation = sensor_pose(nusc, key)
    parts, record = [np.concatenate([points[:, :4], np.zeros((len(points), 1), np.float32)], axis=1)], key
    for _ in range(sweeps - 1):
        if not record["prev"]:
            break
        record = nusc.get("sample_data", record["prev"])
        other = _read_points(Path(dataroot) / record["filename"], sample_token)
        r_other, t_other = sensor_pose(nusc, record)
        xyz = (other[:, :3].astype(np.float64) @ r_other.T + t_other - translation) @ rotation  # into the key frame
        lag = np.full((len(other), 1), (key["timestamp"] - record["timestamp"]) * 1e-6)
        parts.append(np.concatenate([xyz, other[:, 3:4], lag], axis=1).astype(np.float32))
    return np.concatenate(parts)


def run_backbone(module: nn.Module, points: np.ndarray, device: torch.device, sample_token: str
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The module's (feature_map [C_s, H, W], heat_map [C_h, H, W]) of one sweep, checked; a BevMapError
    naming the sample and the output at fault otherwise."""
    with torch.inference_mode():
        out = module(torch.from_numpy(points).to(device))
    name = type(module).__name__
    if not (isinstance(out, (tuple, list)) and len(out) == 2 and all(isinstance(t, torch.Tensor) for t in out)):
        raise BevMapError(f"sample {sample_token}: backbone {name} must return (feature_map, heat_map) tensors, "
                          f"got {type(out).__name__}")
    for field, value in zip(("feature_map", "heat_map"), out):
        if value.dim() != 3:
            raise BevMapError(f"sample {sample_token}: backbone {name} returned {field} of shape "
                              f"{list(value.shape)}, expected [C, H, W] (one sample, no batch dimension)")
    if out[0].shape[1:] != out[1].shape[1:]:
        raise BevMapError(f"sample {sample_token}: backbone {name} returned feature_map {list(out[0].shape)} and "
                          f"heat_map {list(out[1].shape)}: H, W differ")
    return out[0], out[1]


def export(sources: list, module: nn.Module, store: str | Path, geometry: MapGeometry | None = None,
           device: str | torch.device = "cpu", margin: float | None = None, patch_size: int = 8,
           patch_resolution: float = 0.5, heat_layout: tuple[str, ...] | None = None, sweeps: int = 1,
           positions: Mapping[str, np.ndarray] | None = None, progress: bool = True) -> Path:
    """Write the BEV store of every sample of `sources` (NuScenesSource, one per split; their input stage
    decides the detections the store covers) from `module` (module docstring) and return its path.

    geometry: the module's grid (default: `module_geometry(module)`); heat_layout: one name per heat channel
    (default: the module's `heat_layout` attribute, if any); positions: where the store must answer queries
    (default: each source's `detection_positions`, positions.py); margin: metres kept around them (default:
    the writer's).
    """
    geometry = geometry or module_geometry(module)
    heat_layout = heat_layout if heat_layout is not None else getattr(module, "heat_layout", None)
    device = torch.device(device)
    module = module.to(device).eval()
    check_sweeps(sources)
    if positions is None:
        positions = {token: xy for source in sources
                     for token, xy in detection_positions(source, progress=progress).items()}
    options = {} if margin is None else {"margin": margin}
    with BevStoreWriter(store, positions=positions, patch_size=patch_size, patch_resolution=patch_resolution,
                        heat_layout=heat_layout, **options) as writer:
        for source in sources:
            nusc = source.nusc
            for token in bar(source.sample_tokens(), f"BEV maps of split {source.split}", unit="sample",
                             enabled=progress):
                points = load_sweep(nusc, source.dataroot, token, sweeps)
                feature_map, heat_map = run_backbone(module, points, device, token)
                rotation, translation = sensor_pose(nusc, nusc.get("sample_data",
                                                                   nusc.get("sample", token)["data"]["LIDAR_TOP"]))
                origin, yaw = global_geometry(geometry, rotation, translation)
                # the writer checks the widths against the first sample's and the heat layout, and stores float16
                writer.add(token, feature_map, heat_map, geometry.resolution, origin, yaw)
    return Path(store)
