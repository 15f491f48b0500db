"""Writing a BEV store (format in data/bev/store.py, docs/bev-store.md): `BevStoreWriter`, one sample at a time,
and `convert_map_folder` from a per-sample map folder (maps.py)."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nebp_lightning.data.bev.maps import MapBev
from nebp_lightning.data.bev.store import (CELLS, DEFAULT_MARGIN, FORMAT, INDEX, META, VERSION, _INDEX_FIELDS, _error,
                                           _is_number, _padded, coverage_mask)
from nebp_lightning.errors import MissingFileError
from nebp_lightning.progress import bar

def _as_numpy(value: Any, store: Path, sample_token: str, field: str) -> np.ndarray:
    """A map given as a numpy array or a torch tensor (any device, any real dtype) as a numpy array."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        value = (value.float() if value.dtype == torch.bfloat16 else value).numpy()  # numpy has no bfloat16
    array = np.asarray(value)
    if array.dtype.kind not in "fiu":
        raise _error(store, sample_token, field, f"must hold real numbers, got dtype {array.dtype}")
    return array


def _non_finite(array: np.ndarray, store: Path, sample_token: str, field: str) -> None:
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array))
        raise _error(store, sample_token, field, f"{len(bad)} values are NaN or infinite (first at "
                                                 f"[channel, row, column] {bad[0].tolist()})")


class BevStoreWriter:
    """Writes a BEV store (module docstring), one sample at a time: `add(sample_token, feature_map, heat_map,
    resolution, origin, yaw)` with feature_map [C_s, H, W] and heat_map [C_h, H, W] (numpy or torch, any real
    dtype, stored as float16), origin the global (x, y) of cell [0, 0]'s centre, yaw in radians (the geometry
    of maps.py). The first sample fixes C_s and C_h (heat_layout, when given, fixes C_h).

    positions: {sample_token: [N, 2] global xy} where the networks will query each sample (every added sample
    must have an entry), or None to keep whole maps; margin: metres around a position that a query centre
    may lie and still read what the full map gives; patch_size, patch_resolution: the patches that will be
    read (BevStore reads with these). Everything goes to a temporary directory beside path, renamed onto path
    by `close()`: a failed run (an exception in the `with` block) leaves nothing at path."""

    def __init__(self, path: str | Path, positions: Mapping[str, Any] | None = None, margin: float = DEFAULT_MARGIN,
                 patch_size: int = 8, patch_resolution: float = 0.5, heat_layout: Sequence[str] | None = None):
        self.path = Path(path)
        if os.path.lexists(self.path):
            raise _error(self.path, None, "path", "already exists; a store is written once (remove it first)")
        if not (_is_number(margin) and margin >= 0):
            raise _error(self.path, None, "margin", f"must be a non-negative number of metres, got {margin!r}")
        if not (_is_number(patch_size) and int(patch_size) == patch_size and patch_size >= 1):
            raise _error(self.path, None, "patch_size", f"must be a positive integer, got {patch_size!r}")
        if not (_is_number(patch_resolution) and patch_resolution > 0):
            raise _error(self.path, None, "patch_resolution", f"must be a positive number, got {patch_resolution!r}")
        self.positions, self.margin = positions, float(margin)
        self.patch_size, self.patch_resolution = int(patch_size), float(patch_resolution)
        self.reach = (self.patch_size - 1) / 2 * self.patch_resolution + self.margin
        self.heat_layout = None if heat_layout is None else tuple(str(name) for name in heat_layout)
        self.shape_channels: int | None = None
        self.heat_channels: int | None = None if self.heat_layout is None else len(self.heat_layout)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._temporary = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"))
        self._cells = open(self._temporary / CELLS, "wb")  # noqa: SIM115 (open until close or abort)
        self._rows: dict[str, list] = {name: [] for name in _INDEX_FIELDS}
        self._tokens: set[str] = set()
        self._offset = 0
        self._closed = False

    def __enter__(self) -> BevStoreWriter:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def __len__(self) -> int:
        return len(self._tokens)

    def add(self, sample_token: str, feature_map: Any, heat_map: Any, resolution: float, origin: Any,
            yaw: float = 0.0) -> None:
        """Add one sample (class docstring); a BevStoreError naming the store, the sample and the field for
        anything that cannot be stored as given."""
        if self._closed:
            raise _error(self.path, sample_token, "add", "the writer is closed")
        if not isinstance(sample_token, str) or not sample_token:
            raise _error(self.path, None, "sample_token", f"must be a non-empty string, got {sample_token!r}")
        if sample_token in self._tokens:
            raise _error(self.path, sample_token, "sample_token", "added twice")
        shape = _as_numpy(feature_map, self.path, sample_token, "feature_map")
        heat = _as_numpy(heat_map, self.path, sample_token, "heat_map")
        resolution, origin, yaw = self._geometry(sample_token, resolution, origin, yaw)
        self._check_widths(sample_token, shape, heat)
        _non_finite(shape, self.path, sample_token, "feature_map")
        _non_finite(heat, self.path, sample_token, "heat_map")
        height, width = shape.shape[1:]
        mask = self._mask(sample_token, height, width, resolution, origin, yaw)
        with np.errstate(over="ignore"):  # a value beyond float16's range becomes inf, refused below
            cells = np.ascontiguousarray(np.concatenate([shape[:, mask], heat[:, mask]]).T, dtype=np.float16)
        if not np.isfinite(cells).all():
            field = "feature_map" if not np.isfinite(cells[:, :shape.shape[0]]).all() else "heat_map"
            raise _error(self.path, sample_token, field, "values beyond the float16 range (|x| > 65504)")
        bits = np.packbits(mask.ravel())
        chunk = [bits.tobytes(), bytes(_padded(len(bits)) - len(bits)), cells.tobytes()]
        chunk.append(bytes(_padded(len(chunk[2])) - len(chunk[2])))
        crc = 0
        for part in chunk:
            crc = zlib.crc32(part, crc)
            self._cells.write(part)
        row = {"sample_token": sample_token, "resolution": resolution, "origin": origin, "yaw": yaw,
               "height": height, "width": width, "offset": self._offset, "kept": len(cells), "crc32": crc}
        for name, value in row.items():
            self._rows[name].append(value)
        self._tokens.add(sample_token)
        self._offset += sum(len(part) for part in chunk)

    def _geometry(self, sample_token: str, resolution, origin, yaw) -> tuple[float, np.ndarray, float]:
        resolution_ = np.asarray(resolution, dtype=np.float64)
        if resolution_.size != 1 or not math.isfinite(float(resolution_)) or not float(resolution_) > 0:
            raise _error(self.path, sample_token, "resolution", f"must be a positive number, got {resolution!r}")
        origin_ = np.asarray(origin, dtype=np.float64).reshape(-1)
        if origin_.shape != (2,) or not np.isfinite(origin_).all():
            raise _error(self.path, sample_token, "origin", f"must be 2 finite numbers (global x, y), got {origin!r}")
        yaw_ = np.asarray(yaw, dtype=np.float64)
        if yaw_.size != 1 or not math.isfinite(float(yaw_)):
            raise _error(self.path, sample_token, "yaw", f"must be a finite number (radians), got {yaw!r}")
        return float(resolution_), origin_, float(yaw_)

    def _check_widths(self, sample_token: str, shape: np.ndarray, heat: np.ndarray) -> None:
        for field, array in (("feature_map", shape), ("heat_map", heat)):
            if array.ndim != 3 or min(array.shape) < 1:
                raise _error(self.path, sample_token, field, f"must have shape [C, H, W] with C, H, W >= 1, got "
                                                             f"{list(array.shape)}")
        if shape.shape[1:] != heat.shape[1:]:
            raise _error(self.path, sample_token, "heat_map", f"H, W {list(heat.shape[1:])} differ from the "
                                                              f"feature_map's {list(shape.shape[1:])}")
        earlier = "the store's earlier samples have"
        for field, width, fixed, by in (
                ("feature_map", shape.shape[0], self.shape_channels, earlier),
                ("heat_map", heat.shape[0], self.heat_channels,
                 "heat_layout names" if self.heat_layout is not None and not self._tokens else earlier)):
            if fixed is not None and width != fixed:
                raise _error(self.path, sample_token, field, f"has {width} channels, {by} {fixed}")
        self.shape_channels, self.heat_channels = shape.shape[0], heat.shape[0]

    def _mask(self, sample_token: str, height: int, width: int, resolution: float, origin: np.ndarray,
              yaw: float) -> np.ndarray:
        if self.positions is None:
            return np.ones((height, width), dtype=bool)
        if sample_token not in self.positions:
            raise _error(self.path, sample_token, "positions", "has no entry for this sample (give every sample "
                                                               "its query positions, or positions=None)")
        xy = np.asarray(self.positions[sample_token], dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or not np.isfinite(xy).all():
            raise _error(self.path, sample_token, "positions", f"must be finite global xy [N, 2], got "
                                                               f"{list(xy.shape)}")
        return coverage_mask(height, width, resolution, origin, yaw, xy, self.reach)

    def close(self) -> Path:
        """Write the index and meta.json and rename the store onto path; returns path."""
        if self._closed:
            return self.path
        try:
            if not self._tokens:
                raise _error(self.path, None, "samples", "none was added; nothing written")
            self._cells.flush()
            os.fsync(self._cells.fileno())
            self._cells.close()
            rows = self._rows
            index = dict(sample_token=np.asarray(rows["sample_token"], dtype=np.str_),
                         origin=np.stack(rows["origin"]).astype(np.float64),
                         **{name: np.asarray(rows[name], dtype=np.float64) for name in ("resolution", "yaw")},
                         **{name: np.asarray(rows[name], dtype=np.int64) for name in ("height", "width", "offset",
                                                                                       "kept")},
                         crc32=np.asarray(rows["crc32"], dtype=np.uint32))
            with open(self._temporary / INDEX, "wb") as file:
                np.savez(file, **index)
                file.flush()
                os.fsync(file.fileno())
            meta = {"format": FORMAT, "version": VERSION, "shape_channels": self.shape_channels,
                    "heat_channels": self.heat_channels,
                    "heat_layout": list(self.heat_layout) if self.heat_layout is not None else None,
                    "dtype": "float16", "patch_size": self.patch_size, "patch_resolution": self.patch_resolution,
                    "coverage": "full" if self.positions is None else "positions",
                    "margin": None if self.positions is None else self.margin, "samples": len(self._tokens)}
            with open(self._temporary / META, "w") as file:
                file.write(json.dumps(meta, indent=2) + "\n")
                file.flush()
                os.fsync(file.fileno())
            os.chmod(self._temporary, 0o755)  # mkdtemp makes it private; a store is readable like its neighbours
            if os.path.lexists(self.path):
                raise _error(self.path, None, "path", "appeared while the store was written; left as it is")
            os.rename(self._temporary, self.path)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Drop everything written so far (nothing is left at path)."""
        self._closed = True
        self._cells.close()
        shutil.rmtree(self._temporary, ignore_errors=True)



def convert_map_folder(maps: str | Path, store: str | Path, positions: Mapping[str, Any] | None = None,
                       margin: float = DEFAULT_MARGIN, patch_size: int = 8, patch_resolution: float = 0.5,
                       heat_layout: Sequence[str] | None = None, progress: bool = True) -> Path:
    """Write the store `store` from a per-sample map folder (`<sample_token>.npz`, maps.py): every map of the
    folder, or with positions the samples positions names (a missing map is an error); heat_layout: the
    folder's own (its first map's) when None. Returns the store's path."""
    folder = MapBev(maps, cache_size=1)
    tokens = list(positions) if positions is not None else sorted(p.stem for p in Path(maps).glob("*.npz"))
    if not tokens:
        raise MissingFileError(f"BEV map directory {maps} holds no <sample_token>.npz map")
    layout = heat_layout if heat_layout is not None else folder.heat_layout
    with BevStoreWriter(store, positions, margin, patch_size, patch_resolution, layout) as writer:
        for token in bar(tokens, f"converting {Path(maps).name} to a BEV store", unit="sample", enabled=progress):
            shape, heat, resolution, origin, yaw = folder.load(token)
            writer.add(token, shape, heat, resolution, origin, yaw)
    return Path(store)
