"""Exported BEV maps, one file per sample (the MapBev format).

`<directory>/<sample_token>.npz` holds
  shape       [C_s, H, W] float16 or float32, the BEV feature map
  heat        [C_h, H, W] float16 or float32, the BEV heat map (same H, W)
  heat_layout optional [C_h] strings: the tracking class (or other name, e.g. "objectness") of each heat channel
  resolution  scalar, metres per cell
  origin      [2], global (x, y) of the centre of cell [0, 0]
  yaw         scalar, radians: the column index j grows along u = (cos yaw, sin yaw), the row index i along
              v = (-sin yaw, cos yaw); 0 for a map aligned with the global axes
so cell [i, j] is centred at origin + j * resolution * u + i * resolution * v. A detector exporting its
ego-frame map writes the ego position minus the map's half extent as origin and the ego yaw as yaw.
Any widths C_s, C_h: the first file a MapBev reads fixes them (and the heat layout) for the directory; a later
file of another width is a BevMapError. Patches are sampled bilinearly (torch.nn.functional.grid_sample),
zeros outside the map. `write_map` writes this format.
"""

from __future__ import annotations

import math
import zipfile
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nebp_lightning.data.bev.source import CPU, BevMapError, BevSource
from nebp_lightning.errors import MissingFileError


def write_map(path: str | Path, shape: np.ndarray, heat: np.ndarray, resolution: float,
              origin: tuple[float, float], yaw: float = 0.0, heat_layout: Sequence[str] | None = None) -> Path:
    """Write one sample's maps in the MapBev format (module docstring); returns the path."""
    path = Path(path)
    shape, heat = np.asarray(shape), np.asarray(heat)
    _check_map_arrays(path, shape, heat)
    extra = {}
    if heat_layout is not None:
        extra["heat_layout"] = np.asarray([str(name) for name in heat_layout], dtype=np.str_)
        _check_layout(path, extra["heat_layout"], heat.shape[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, shape=shape, heat=heat, resolution=np.float64(resolution),
                        origin=np.asarray(origin, dtype=np.float64), yaw=np.float64(yaw), **extra)
    return path


def _check_map_arrays(path: Path, shape: np.ndarray, heat: np.ndarray) -> None:
    for key, value in (("shape", shape), ("heat", heat)):
        if value.ndim != 3 or value.shape[0] < 1:
            raise BevMapError(f"{path}: array {key!r} must have shape [C, H, W] with C >= 1, got {value.shape}")
    if shape.shape[1:] != heat.shape[1:]:
        raise BevMapError(f"{path}: arrays 'shape' {shape.shape} and 'heat' {heat.shape} differ in H, W")


def _check_layout(path: Path, layout: np.ndarray, heat_channels: int) -> None:
    if layout.shape != (heat_channels,) or layout.dtype.kind != "U":
        raise BevMapError(f"{path}: 'heat_layout' must be {heat_channels} strings (one per heat channel), got "
                          f"{layout.dtype} {layout.shape}")


def _npy_shape(archive: zipfile.ZipFile, path: Path, key: str) -> tuple[int, ...]:
    """The shape of array `key` of an .npz from its .npy header (nothing decompressed beyond the header)."""
    try:
        with archive.open(f"{key}.npy") as member:
            version = np.lib.format.read_magic(member)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            return tuple(read(member)[0])
    except KeyError:
        raise BevMapError(f"{path}: missing array {key!r}") from None
    except ValueError as err:
        raise BevMapError(f"{path}: array {key!r} is not a valid .npy array ({err})") from None


class MapBev(BevSource):
    """Patches from exported BEV maps, `<directory>/<sample_token>.npz` (format in the module docstring).

    shape_channels, heat_channels and heat_layout are those of the first file read (asking for them before
    any patch reads the headers of the directory's first file in name order); every later file must match."""

    def __init__(self, directory: str | Path, patch_size: int = 8, resolution: float = 0.5, cache_size: int = 4):
        super().__init__(patch_size, resolution)
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise MissingFileError(f"BEV map directory {self.directory} does not exist")
        self._cache: OrderedDict[str, tuple] = OrderedDict()
        self._cache_size = cache_size
        self._widths: tuple[int, int, tuple[str, ...] | None, Path] | None = None  # fixed by the first file read

    @property
    def shape_channels(self) -> int:
        return self._fixed_widths()[0]

    @property
    def heat_channels(self) -> int:
        return self._fixed_widths()[1]

    @property
    def heat_layout(self) -> tuple[str, ...] | None:
        return self._fixed_widths()[2]

    def _fixed_widths(self) -> tuple[int, int, tuple[str, ...] | None, Path]:
        if self._widths is None:
            first = next(iter(sorted(self.directory.glob("*.npz"))), None)
            if first is None:
                raise MissingFileError(f"BEV map directory {self.directory} holds no <sample_token>.npz map: "
                                       f"its channel widths are unknown")
            try:
                with zipfile.ZipFile(first) as archive:
                    shape, heat = _npy_shape(archive, first, "shape"), _npy_shape(archive, first, "heat")
            except zipfile.BadZipFile as err:
                raise BevMapError(f"{first}: not an .npz archive ({err})") from None
            if len(shape) != 3 or len(heat) != 3:
                raise BevMapError(f"{first}: arrays 'shape' {shape} and 'heat' {heat} must have shape [C, H, W]")
            layout = None
            with np.load(first, allow_pickle=False) as data:
                if "heat_layout" in data.files:
                    value = data["heat_layout"]
                    _check_layout(first, value, heat[0])
                    layout = tuple(str(name) for name in value)
            self._widths = (shape[0], heat[0], layout, first)
        return self._widths

    def _check_widths(self, path: Path, shape: np.ndarray, heat: np.ndarray, layout: tuple[str, ...] | None) -> None:
        """A BevMapError naming the file, the field and both widths if this file differs from the first one read."""
        if self._widths is None:
            self._widths = (shape.shape[0], heat.shape[0], layout, path)
            return
        shape_channels, heat_channels, first_layout, first = self._widths
        for key, width, fixed in (("shape", shape.shape[0], shape_channels), ("heat", heat.shape[0], heat_channels)):
            if width != fixed:
                raise BevMapError(f"{path}: array {key!r} has {width} channels, but the maps of {self.directory} "
                                  f"have {fixed} ({first.name})")
        if layout != first_layout:
            raise BevMapError(f"{path}: 'heat_layout' {layout} differs from {first_layout} of {first.name}")

    def load(self, sample_token: str) -> tuple[torch.Tensor, torch.Tensor, float, np.ndarray, float]:
        """(shape [C_s, H, W], heat [C_h, H, W] float32 tensors, resolution, origin [2], yaw), validated."""
        if sample_token in self._cache:
            self._cache.move_to_end(sample_token)
            return self._cache[sample_token]
        path = self.directory / f"{sample_token}.npz"
        if not path.is_file():
            raise MissingFileError(f"no BEV map for sample {sample_token}: {path} does not exist")
        with np.load(path, allow_pickle=False) as data:
            for key in ("shape", "heat", "resolution", "origin", "yaw"):
                if key not in data.files:
                    raise BevMapError(f"{path}: missing array {key!r} (has {sorted(data.files)})")
            shape, heat = data["shape"], data["heat"]
            resolution, origin, yaw = data["resolution"], data["origin"], data["yaw"]
            layout = data["heat_layout"] if "heat_layout" in data.files else None
        _check_map_arrays(path, shape, heat)
        if layout is not None:
            _check_layout(path, layout, heat.shape[0])
            layout = tuple(str(name) for name in layout)
        self._check_widths(path, shape, heat, layout)
        if resolution.size != 1 or not float(resolution) > 0 or not math.isfinite(float(resolution)):
            raise BevMapError(f"{path}: 'resolution' must be a positive scalar, got {resolution}")
        if origin.shape != (2,) or not np.isfinite(origin).all():
            raise BevMapError(f"{path}: 'origin' must be 2 finite numbers (global x, y), got {origin}")
        if yaw.size != 1 or not math.isfinite(float(yaw)):
            raise BevMapError(f"{path}: 'yaw' must be a finite scalar, got {yaw}")
        entry = (torch.from_numpy(shape.astype(np.float32)), torch.from_numpy(heat.astype(np.float32)),
                 float(resolution), origin.astype(np.float64), float(yaw))
        self._cache[sample_token] = entry
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return entry

    def patches(self, sample_token: str, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape, heat, resolution, origin, yaw = self.load(sample_token)
        points = self.patch_points(xy)  # [N, S, S, 2]
        n, s = points.shape[0], self.patch_size
        delta = points - torch.as_tensor(origin, device=CPU)
        u = torch.tensor([math.cos(yaw), math.sin(yaw)], dtype=torch.float64, device=CPU)
        v = torch.tensor([-math.sin(yaw), math.cos(yaw)], dtype=torch.float64, device=CPU)
        col, row = (delta @ u) / resolution, (delta @ v) / resolution
        height, width = shape.shape[1:]
        # grid_sample, align_corners=False: the centre of cell j sits at (2 j + 1) / W - 1.
        grid = torch.stack([(2 * col + 1) / width - 1, (2 * row + 1) / height - 1], dim=-1)
        grid = grid.reshape(1, n * s, s, 2).to(torch.float32)
        both = torch.cat([shape, heat])[None]
        sampled = F.grid_sample(both, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled[0].reshape(-1, n, s, s).permute(1, 0, 2, 3).contiguous()
        return sampled[:, :len(shape)], sampled[:, len(shape):]


