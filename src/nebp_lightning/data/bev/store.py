"""The BEV feature store: a split's BEV maps (or several splits'), written once, read at random by sample
token, keeping only the map cells that the networks' patches can read (paper Sec. III-B: S x S patches at
each measurement, eq. D2, and at a PO's previous estimate, eq. D1). Description, sizes, commands:
docs/bev-store.md. This module holds the format and the reader (BevStore); store_writer.py writes it.

A store is a directory:
  meta.json   {"format": "nebp-bev-store", "version": 1, "shape_channels", "heat_channels", "heat_layout",
              "dtype": "float16", "patch_size", "patch_resolution", "coverage": "positions" | "full",
              "margin", "samples"}
  index.npz   one row per sample: sample_token, its map geometry (resolution, origin [2], yaw, height,
              width; as in the per-sample .npz format of maps.py), offset (bytes into cells.bin), kept (cells
              kept) and crc32 (of the sample's chunk)
  cells.bin   per sample, at its offset, a chunk: the kept-cell mask (H * W bits, row-major, np.packbits,
              padded to ALIGN bytes), then the kept cells in row-major order, [kept, C_s + C_h] float16
              (channels last: shape channels, then heat channels), padded to ALIGN bytes.

Coverage: with positions (where the networks will query: the post-input-stage detections), a sample keeps
every cell that a bilinear read at a point within reach = (S - 1) / 2 * patch_resolution + margin metres of
one of its positions, in global x and in global y, can use (`coverage_mask`). So a patch whose centre lies
within `margin` of a position (in x and in y) reads what the full map gives (to float16 rounding); elsewhere
a cell that is not kept reads as 0, like a cell beyond the map's edge. Without positions the whole map is kept.

Cells, not tiles: a sample keeps exactly the cells its queries can touch; blocks of T x T cells would keep
several times more (docs/bev-store.md) and a read decodes the whole chunk anyway (one contiguous read, its
checksum, one float16 -> float32 conversion), so its cost grows with the bytes kept.
"""

from __future__ import annotations

import json
import math
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from nebp_lightning.data.bev.source import CPU, BevMapError, BevSource
from nebp_lightning.errors import MissingFileError

FORMAT = "nebp-bev-store"
VERSION = 1
META, INDEX, CELLS = "meta.json", "index.npz", "cells.bin"
ALIGN = 64  # bytes: every chunk and its cells start at a multiple of this in cells.bin
DEFAULT_MARGIN = 1.0  # metres
_SLACK = 1e-6  # cells: the coverage test keeps a cell that float rounding of a boundary point might reach
_INDEX_FIELDS = ("sample_token", "resolution", "origin", "yaw", "height", "width", "offset", "kept", "crc32")


class BevStoreError(BevMapError):
    """A BEV store that is malformed, corrupt or does not fit what is asked of it; the message names the
    store, the sample token (where one is at fault) and the field."""


def _error(store: Path, sample_token: str | None, field: str, text: str) -> BevStoreError:
    sample = f"sample {sample_token!r}: " if sample_token is not None else ""
    return BevStoreError(f"BEV store {store}: {sample}{field}: {text}")


def is_bev_store(path: str | Path) -> bool:
    """Whether path is a BEV store directory (it holds a meta.json), as opposed to a per-sample map folder."""
    return (Path(path) / META).is_file()


def cell_coordinates(points: np.ndarray, resolution: float, origin: np.ndarray, yaw: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(column, row) map coordinates, in cells, of global points [..., 2] (float64): cell [i, j] is centred
    at origin + j * resolution * u + i * resolution * v, u = (cos yaw, sin yaw), v = (-sin yaw, cos yaw)."""
    delta = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    cos, sin = math.cos(yaw), math.sin(yaw)
    return ((delta[..., 0] * cos + delta[..., 1] * sin) / resolution,
            (-delta[..., 0] * sin + delta[..., 1] * cos) / resolution)


def coverage_mask(height: int, width: int, resolution: float, origin: np.ndarray, yaw: float,
                  positions: np.ndarray, reach: float) -> np.ndarray:
    """[H, W] bool: the cells a bilinear read at some point q with |q - p| <= reach in global x and in global
    y, for some p in positions [N, 2], can use (a nonzero weight needs |column - j| < 1 and |row - i| < 1).

    Exact, by separating axes: the square of half side reach around p (axes the global x and y, seen from the
    map rotated by -yaw) meets the square of half side 1 around cell [i, j] (the map's axes)."""
    mask = np.zeros((height, width), dtype=bool)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    if not len(positions):
        return mask
    cos, sin = math.cos(yaw), math.sin(yaw)
    half = reach / resolution  # the query square's half side in cells
    spread = abs(cos) + abs(sin)  # half extent of a unit-half-side square projected onto the other's axis
    bound = 1.0 + half * spread + _SLACK
    col, row = cell_coordinates(positions, resolution, origin, yaw)
    steps = np.arange(-math.ceil(bound), math.ceil(bound) + 1)
    cols = np.floor(col).astype(np.int64)[:, None, None] + steps[None, None, :]
    rows = np.floor(row).astype(np.int64)[:, None, None] + steps[None, :, None]
    d_col, d_row = cols - col[:, None, None], rows - row[:, None, None]
    near = (np.abs(d_col) <= bound) & (np.abs(d_row) <= bound)
    near &= np.abs(d_col * cos - d_row * sin) <= half + spread + _SLACK  # along global x: (cos, -sin) in (col, row)
    near &= np.abs(d_col * sin + d_row * cos) <= half + spread + _SLACK  # along global y: (sin, cos)
    near &= (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    rows, cols = np.broadcast_to(rows, near.shape), np.broadcast_to(cols, near.shape)
    mask[rows[near], cols[near]] = True
    return mask


def chunk_bytes(height: int, width: int, kept: int, channels: int) -> int:
    """Bytes of one sample's chunk in cells.bin: the padded mask and the padded float16 cells."""
    return _padded(-(-height * width // 8)) + _padded(2 * kept * channels)


def _is_number(value: Any) -> bool:
    """A finite real number (numpy scalars too), not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and math.isfinite(value)


def _padded(size: int) -> int:
    return -(-size // ALIGN) * ALIGN


@dataclass
class _Sample:
    """One sample's chunk ready to read: cells [kept, C] float16 (a view of the chunk read), rank [H + 2,
    W + 2] the row of each map cell in cells, kept (the zero row) at cells not kept and on a border around the
    map, and the map geometry."""

    cells: torch.Tensor
    rank: np.ndarray
    resolution: float
    origin: np.ndarray
    yaw: float


class BevStore(BevSource):
    """A BEV store (module docstring) as a BevSource: `patches(sample_token, xy)` reads the sample's chunk
    from cells.bin (one positioned read), checks its crc32, and samples the patches bilinearly with zeros
    outside the map and at cells not kept (what MapBev gives from the full maps wherever the store covers the
    query). Patch size and resolution are the store's (meta.json); the last cache_size samples read stay
    decoded. shape_channels, heat_channels and heat_layout are the store's."""

    def __init__(self, path: str | Path, cache_size: int = 4):
        self.path = Path(path)
        if not self.path.is_dir():
            raise MissingFileError(f"BEV store {self.path} does not exist")
        meta = self._read_meta()
        super().__init__(meta["patch_size"], meta["patch_resolution"])
        self.shape_channels, self.heat_channels = meta["shape_channels"], meta["heat_channels"]
        self.heat_layout = None if meta["heat_layout"] is None else tuple(meta["heat_layout"])
        self.coverage, self.margin = meta["coverage"], meta["margin"]
        self.channels = self.shape_channels + self.heat_channels
        self.index = self._read_index(meta["samples"])
        self._row = {str(token): k for k, token in enumerate(self.index["sample_token"])}
        if len(self._row) != len(self.index["sample_token"]):
            raise _error(self.path, None, INDEX, "sample_token: a sample appears twice")
        self._cells = self._open_cells()
        self._cache: OrderedDict[str, _Sample] = OrderedDict()
        self._cache_size = int(cache_size)
        self._scratch: torch.Tensor | None = None
        self._verified = np.zeros(len(self._row), dtype=bool)  # chunks checked: the file never changes under it

    def __len__(self) -> int:
        return len(self._row)

    def __getstate__(self) -> dict:
        # pickled (for a spawned process, a deepcopy): the cells file is opened again there, never copied
        return {**self.__dict__, "_cells": None, "_cache": OrderedDict(), "_scratch": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._cells = self._open_cells()

    def __contains__(self, sample_token: object) -> bool:
        return sample_token in self._row

    def sample_tokens(self) -> list[str]:
        """The stored sample tokens in the order they were written."""
        return list(self._row)

    def _read_meta(self) -> dict:
        path = self.path / META
        try:
            meta = json.loads(path.read_text())
        except FileNotFoundError:
            raise _error(self.path, None, META, "is missing") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise _error(self.path, None, META, f"not valid JSON ({err})") from None
        if not isinstance(meta, dict):
            raise _error(self.path, None, META, f"expected an object, got {type(meta).__name__}")
        if meta.get("format") != FORMAT:
            raise _error(self.path, None, f"{META} format", f"expected {FORMAT!r}, got {meta.get('format')!r}")
        if meta.get("version") != VERSION:
            raise _error(self.path, None, f"{META} version", f"this reader knows version {VERSION}, got "
                                                             f"{meta.get('version')!r}")

        def integer(value):
            return isinstance(value, int) and not isinstance(value, bool) and value >= 1

        checks = {"shape_channels": (integer, "a positive integer"), "heat_channels": (integer, "a positive integer"),
                  "patch_size": (integer, "a positive integer"),
                  "patch_resolution": (lambda v: _is_number(v) and v > 0, "a positive number"),
                  "samples": (lambda v: integer(v) or v == 0, "a non-negative integer"),
                  "dtype": (lambda v: v == "float16", "'float16'"),
                  "coverage": (lambda v: v in ("positions", "full"), "'positions' or 'full'"),
                  "margin": (lambda v: v is None or (_is_number(v) and v >= 0), "null or a non-negative number"),
                  "heat_layout": (lambda v: v is None or (isinstance(v, list) and all(isinstance(s, str) for s in v)
                                                         and len(v) == meta.get("heat_channels")),
                                  "null or one string per heat channel")}
        for key, (ok, expected) in checks.items():
            if key not in meta:
                raise _error(self.path, None, f"{META} {key}", "is missing")
            if not ok(meta[key]):
                raise _error(self.path, None, f"{META} {key}", f"must be {expected}, got {meta[key]!r}")
        return meta

    def _read_index(self, samples: int) -> dict[str, np.ndarray]:
        path = self.path / INDEX
        if not path.is_file():
            raise _error(self.path, None, INDEX, "is missing")
        try:
            with np.load(path, allow_pickle=False) as data:
                index = {name: data[name] for name in data.files}
        except (ValueError, OSError, EOFError) as err:
            raise _error(self.path, None, INDEX, f"cannot be read ({err})") from None
        for name in _INDEX_FIELDS:
            if name not in index:
                raise _error(self.path, None, f"{INDEX} {name}", "is missing")
            if len(index[name]) != samples:
                raise _error(self.path, None, f"{INDEX} {name}", f"has {len(index[name])} rows, {META} says "
                                                                 f"{samples} samples")
        if index["origin"].shape != (samples, 2):
            raise _error(self.path, None, f"{INDEX} origin", f"must be [samples, 2], got {index['origin'].shape}")
        return index

    def _open_cells(self):
        path = self.path / CELLS
        if not path.is_file():
            raise _error(self.path, None, CELLS, "is missing")
        size = path.stat().st_size
        index = self.index
        ends = index["offset"] + [chunk_bytes(h, w, k, self.channels)
                                  for h, w, k in zip(index["height"], index["width"], index["kept"])]
        short = np.flatnonzero(ends > size)
        if len(short):
            k = int(short[0])
            raise _error(self.path, str(index["sample_token"][k]), CELLS,
                         f"is truncated: {size} bytes, the sample's chunk ends at byte {int(ends[k])}")
        # read a chunk at a time into memory of its own (`_read_chunk`), not through a memory map: pages of a
        # map touched by every epoch's reads would count as the process's resident memory, the whole store's size
        return open(path, "rb")  # noqa: SIM115 (open while the store is)

    def _read_chunk(self, sample_token: str, offset: int, size: int) -> np.ndarray:
        chunk = np.empty(size, dtype=np.uint8)
        self._cells.seek(offset)
        if self._cells.readinto(memoryview(chunk)) != size:
            raise _error(self.path, sample_token, CELLS, f"is truncated: the sample's chunk at byte {offset} is "
                                                         f"{size} bytes")
        return chunk

    def load(self, sample_token: str) -> _Sample:
        """The sample's chunk, checked against its crc32 when it is read from cells.bin (the last cache_size
        samples read are kept)."""
        sample = self._cache.get(sample_token)
        if sample is not None:
            self._cache.move_to_end(sample_token)
            return sample
        k = self._row.get(sample_token)
        if k is None:
            raise _error(self.path, sample_token, "sample_token", f"is not in the store ({len(self._row)} samples)")
        index = self.index
        height, width, kept = int(index["height"][k]), int(index["width"][k]), int(index["kept"][k])
        offset = int(index["offset"][k])
        chunk = self._read_chunk(sample_token, offset, chunk_bytes(height, width, kept, self.channels))
        crc = int(index["crc32"][k]) if self._verified[k] else zlib.crc32(chunk)
        if crc != int(index["crc32"][k]):
            raise _error(self.path, sample_token, CELLS, f"the chunk at byte {offset} fails its crc32 check "
                                                         f"(stored {int(index['crc32'][k]):#010x}, read {crc:#010x}): "
                                                         f"the file is corrupt")
        mask = np.unpackbits(chunk[:-(-height * width // 8)], count=height * width).view(bool)
        rank = np.full((height + 2, width + 2), kept, dtype=np.int32)  # a border of the zero row (index kept)
        inner = np.cumsum(mask, dtype=np.int32) - 1
        inner[~mask] = kept
        rank[1:-1, 1:-1] = inner.reshape(height, width)
        if mask.sum() != kept:
            raise _error(self.path, sample_token, f"{INDEX} kept", f"{kept} cells, the chunk's mask keeps "
                                                                   f"{mask.sum()}")
        start = _padded(-(-height * width // 8))
        cells = torch.from_numpy(chunk[start:start + 2 * kept * self.channels].view(np.float16))
        cells = cells.view(kept, self.channels)
        self._verified[k] = True
        sample = _Sample(cells, rank, float(index["resolution"][k]), index["origin"][k],
                         float(index["yaw"][k]))
        self._cache[sample_token] = sample
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return sample

    def _float32_cells(self, kept: int) -> torch.Tensor:
        """[kept + 1, C] float32, the last row zeros: a buffer kept across reads (a fresh one per read would
        cost more than filling it: the memory's first touch)."""
        if self._scratch is None or len(self._scratch) < kept + 1:
            self._scratch = torch.empty((kept + 1) * 5 // 4, self.channels, device=CPU)
        cells = self._scratch[:kept + 1]
        cells[kept] = 0.0
        return cells

    def patches(self, sample_token: str, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sample = self.load(sample_token)
        points = self.patch_points(xy).numpy()  # [N, S, S, 2]
        n, s = points.shape[0], self.patch_size
        col, row = cell_coordinates(points.reshape(-1, 2), sample.resolution, sample.origin, sample.yaw)
        kept = len(sample.cells)
        index, weight = _bilinear(col, row, sample.rank)
        cells = self._float32_cells(kept)
        cells[:kept].copy_(sample.cells)
        values = F.embedding_bag(torch.from_numpy(index), cells, per_sample_weights=torch.from_numpy(weight),
                                 mode="sum")  # [N * S * S, C]: each point's 4 neighbours weighted and summed
        values = values.view(n, s, s, self.channels).permute(0, 3, 1, 2)
        return values[:, :self.shape_channels], values[:, self.shape_channels:]


def _bilinear(col: np.ndarray, row: np.ndarray, rank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows of the 4 bilinear neighbours in a sample's cells [P, 4] int32, their weights [P, 4] float32) of
    points at map coordinates col, row [P] (grid_sample's bilinear weights, align_corners=False); rank
    [H + 2, W + 2]: the row of each map cell with a border of zero rows around the map, where a neighbour
    outside the map is clipped to."""
    height, width = rank.shape[0] - 2, rank.shape[1] - 2
    i0, j0 = np.floor(row), np.floor(col)
    steps = np.arange(2, dtype=np.int32)
    # clipped in float first: a point far beyond the map must not overflow int32
    rows = np.clip(np.clip(i0, -2, height).astype(np.int32)[:, None] + steps, -1, height) + 1  # rows i0, i0 + 1
    cols = np.clip(np.clip(j0, -2, width).astype(np.int32)[:, None] + steps, -1, width) + 1
    index = rank.reshape(-1)[(rows[:, :, None] * (width + 2) + cols[:, None, :]).reshape(-1, 4)]
    fr, fc = (row - i0).astype(np.float32), (col - j0).astype(np.float32)
    weight = np.stack([1 - fr, fr], 1)[:, :, None] * np.stack([1 - fc, fc], 1)[:, None, :]
    return index, weight.reshape(-1, 4)
