"""Bird's-eye-view (BEV) feature patches: the shape and heat features of paper Sec. III-B (eqs. D1, D2).

The detector backbone's BEV feature map (64 shape channels) and heat map (32 channels) are sampled in a
square patch of S x S cells around query positions (a PO's previous estimate, a measurement's position).

Patch layout (every BevSource): `patches(sample_token, xy)` with xy [N, 2] global positions returns
(shape [N, 64, S, S], heat [N, 32, S, S]) float32. The patch is aligned with the global axes: cell
[r, c] is centred at xy + ((c - (S - 1) / 2) * resolution, (r - (S - 1) / 2) * resolution), i.e. columns
run along global x and rows along global y. N may be 0.

On-disk format of exported maps (MapBev), one file per sample: `<directory>/<sample_token>.npz` holding
  shape       [64, H, W] float16 or float32, the BEV feature map
  heat        [32, H, W] float16 or float32, the BEV heat map (same H, W)
  resolution  scalar, metres per cell
  origin      [2], global (x, y) of the centre of cell [0, 0]
  yaw         scalar, radians: the column index j grows along u = (cos yaw, sin yaw), the row index i along
              v = (-sin yaw, cos yaw); 0 for a map aligned with the global axes
so cell [i, j] is centred at origin + j * resolution * u + i * resolution * v. A detector exporting its
ego-frame map writes the ego position minus the map's half extent as origin and the ego yaw as yaw.
Patches are sampled bilinearly (torch.nn.functional.grid_sample), zeros outside the map. `write_map`
writes this format.

SyntheticBev renders patches of the synthetic world on demand from `root/bev/world.npz` (written by
nebp_lightning.data.synthetic): each emitter (object, false alarm, duplicate) of a sample adds a feature
vector times a Gaussian footprint of its size (standard deviations length / 4 + 0.25 m and width / 4 +
0.25 m along and across its heading), scaled by its amplitude (weak for occluded objects and false
evidence), on top of a smooth random background field (random Fourier features, std
background_noise per channel).
- shape: an object's 64-d appearance signature cos(w t) b_i + sin(w t) d_i (b_i, d_i orthogonal,
  unit-variance channels; w = signature_drift_per_s; t the sample time in its scene), persistent and
  slowly drifting, plus per-frame noise N(0, signature_noise^2); false evidence gets a fresh random
  signature every frame (inconsistent).
- heat: class evidence in channel group 4c..4c+3 of tracking class c (index into TRACKING_CLASSES) and
  objectness in channels 28..31, each times (1 + N(0, heat_noise^2)); false evidence has half the class
  evidence and a random second class group.
Values are a deterministic function of (seed, sample, position): repeated and overlapping queries agree.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError, MissingFileError, UserError

SHAPE_CHANNELS = 64
HEAT_CHANNELS = 32
HEAT_GROUP = 4  # heat channels per tracking class; the last 4 channels are objectness
_BACKGROUND_WAVES = 16
_SAMPLE_CACHE = 1024  # SyntheticBev keeps the emitters and background of this many samples (~25 kB each)
_REACH_SIGMAS = 9.0  # beyond this many standard deviations an emitter's footprint is below 3e-18 of its amplitude


class BevMapError(UserError, ValueError):
    """A BEV map file that does not follow the format of this module."""


# Row c: the heat channels in the order class_aligned_heat gives a patch of class c, [classes, 32], built once.
_ALIGNED_CHANNELS = torch.tensor([[HEAT_GROUP * g + k
                                   for g in [c] + [g for g in range(len(TRACKING_CLASSES)) if g != c]
                                   + [len(TRACKING_CLASSES)] for k in range(HEAT_GROUP)]
                                  for c in range(len(TRACKING_CLASSES))], dtype=torch.long)
_ALIGNED_CHANNELS_ON: dict[torch.device, torch.Tensor] = {}  # its copy on each device used


def class_aligned_heat(heat: torch.Tensor, class_index: torch.Tensor) -> torch.Tensor:
    """heat [N, 32, S, S] with each row's channel groups reordered for its class c = class_index[n]: group c
    (channels 4c..4c+3) first, then the other tracking classes' groups in TRACKING_CLASSES order, then the
    objectness channels 28..31 (the layout of the module docstring). A network then reads "the evidence for
    the class this box claims" at fixed channels, whatever the class (not in the paper; the NEBP+ switch
    `model.networks.heat_class_aligned`)."""
    num_classes = len(TRACKING_CLASSES)
    if heat.dim() != 4 or heat.shape[1] != HEAT_CHANNELS:
        raise ValueError(f"class_aligned_heat needs heat patches [N, {HEAT_CHANNELS}, S, S], got {list(heat.shape)}")
    if class_index.shape != heat.shape[:1]:
        raise ValueError(f"class_aligned_heat needs one class index per patch ({heat.shape[0]}), got "
                         f"{list(class_index.shape)}")
    # checked on the CPU only: on a GPU the check would wait for the device at every encode (the indices come
    # from `nn.features.class_indices` there)
    if len(class_index) and class_index.device.type == "cpu" and not (
            0 <= int(class_index.min()) and int(class_index.max()) < num_classes):
        raise ValueError(f"class_aligned_heat: class indices must lie in [0, {num_classes}), got "
                         f"{class_index.min().item()}..{class_index.max().item()}")
    channels = _ALIGNED_CHANNELS_ON.get(heat.device)
    if channels is None:
        channels = _ALIGNED_CHANNELS_ON[heat.device] = _ALIGNED_CHANNELS.to(heat.device)
    index = torch.index_select(channels, 0, class_index.to(heat.device).long())  # [N, 32]
    return heat.gather(1, index[:, :, None, None].expand_as(heat))


# The maps are numpy arrays: patches are computed on the CPU (the enhancer moves them to the networks' device).
CPU = torch.device("cpu")

class BevSource:
    """Where shape and heat patches come from. Subclasses implement `patches`."""

    has_features: bool = True

    def __init__(self, patch_size: int = 8, resolution: float = 0.5):
        if int(patch_size) != patch_size or patch_size < 1:
            raise ConfigError(f"BEV patch_size must be a positive integer, got {patch_size!r}")
        if not resolution > 0:
            raise ConfigError(f"BEV resolution must be positive, got {resolution!r}")
        self.patch_size = int(patch_size)
        self.resolution = float(resolution)

    def patches(self, sample_token: str, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def patch_points(self, xy: torch.Tensor) -> torch.Tensor:
        """[N, S, S, 2] global positions of the patch cell centres around xy [N, 2] (float64)."""
        xy = torch.as_tensor(xy, dtype=torch.float64, device=CPU)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"BEV query positions must have shape [N, 2], got {tuple(xy.shape)}")
        s = self.patch_size
        offset = (torch.arange(s, dtype=torch.float64, device=CPU) - (s - 1) / 2) * self.resolution
        rows, cols = torch.meshgrid(offset, offset, indexing="ij")
        return xy[:, None, None, :] + torch.stack([cols, rows], dim=-1)[None]


class NoBev(BevSource):
    """A data set without BEV maps: has_features is False, patches are empty ([N, 0, S, S])."""

    has_features = False

    def patches(self, sample_token: str, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = int(xy.shape[0])
        empty = torch.zeros(n, 0, self.patch_size, self.patch_size, device=CPU)
        return empty, empty.clone()


class PatchCache:
    """A BEV source's patches of each sample at one set of points, kept across calls (training epochs): the
    measurements of a sample never change, so their patches are rendered once. A hit needs the very same
    points (compared exactly), so a changed input is rendered anew, never served stale. At most max_bytes of
    patches are kept (the least recently used sample goes first)."""

    def __init__(self, source: BevSource, max_bytes: int = 2**30) -> None:
        self.source, self.max_bytes = source, int(max_bytes)
        self._entries: OrderedDict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = OrderedDict()
        self._bytes = 0

    def patches(self, sample_token: str, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        entry = self._entries.get(sample_token)
        if entry is not None and entry[0].shape == xy.shape and torch.equal(entry[0], xy):
            self._entries.move_to_end(sample_token)
            return entry[1], entry[2]
        shape, heat = self.source.patches(sample_token, xy)
        self._store(sample_token, (xy.clone(), shape, heat))
        return shape, heat

    def _store(self, sample_token: str, entry: tuple) -> None:
        if sample_token in self._entries:
            self._bytes -= _nbytes(self._entries.pop(sample_token))
        size = _nbytes(entry)
        if size > self.max_bytes:
            return
        self._entries[sample_token] = entry
        self._bytes += size
        while self._bytes > self.max_bytes:
            self._bytes -= _nbytes(self._entries.popitem(last=False)[1])


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def write_map(path: str | Path, shape: np.ndarray, heat: np.ndarray, resolution: float,
              origin: tuple[float, float], yaw: float = 0.0) -> Path:
    """Write one sample's maps in the MapBev format (module docstring); returns the path."""
    path = Path(path)
    shape, heat = np.asarray(shape), np.asarray(heat)
    _check_map_arrays(path, shape, heat)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, shape=shape, heat=heat, resolution=np.float64(resolution),
                        origin=np.asarray(origin, dtype=np.float64), yaw=np.float64(yaw))
    return path


def _check_map_arrays(path: Path, shape: np.ndarray, heat: np.ndarray) -> None:
    for key, value, channels in (("shape", shape, SHAPE_CHANNELS), ("heat", heat, HEAT_CHANNELS)):
        if value.ndim != 3 or value.shape[0] != channels:
            raise BevMapError(f"{path}: array {key!r} must have shape [{channels}, H, W], got {value.shape}")
    if shape.shape[1:] != heat.shape[1:]:
        raise BevMapError(f"{path}: arrays 'shape' {shape.shape} and 'heat' {heat.shape} differ in H, W")


class MapBev(BevSource):
    """Patches from exported BEV maps, `<directory>/<sample_token>.npz` (format in the module docstring)."""

    def __init__(self, directory: str | Path, patch_size: int = 8, resolution: float = 0.5, cache_size: int = 4):
        super().__init__(patch_size, resolution)
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise MissingFileError(f"BEV map directory {self.directory} does not exist")
        self._cache: OrderedDict[str, tuple] = OrderedDict()
        self._cache_size = cache_size

    def load(self, sample_token: str) -> tuple[torch.Tensor, torch.Tensor, float, np.ndarray, float]:
        """(shape [64, H, W], heat [32, H, W] float32 tensors, resolution, origin [2], yaw), validated."""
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
        _check_map_arrays(path, shape, heat)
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
        return sampled[:, :SHAPE_CHANNELS], sampled[:, SHAPE_CHANNELS:]


@dataclass
class _SampleField:
    """The emitters of one synthetic sample (xy float64, the rest float32 as stored) and its background waves."""

    xy: torch.Tensor
    cos_yaw: torch.Tensor
    sin_yaw: torch.Tensor
    sigma_w: torch.Tensor
    sigma_l: torch.Tensor
    amplitude: torch.Tensor
    shape_vec: torch.Tensor
    heat_vec: torch.Tensor
    reference: torch.Tensor
    shape_background: tuple
    heat_background: tuple

    def footprint(self, delta: torch.Tensor, emitter: torch.Tensor | None = None) -> torch.Tensor:
        """amplitude * the Gaussian footprint at offsets delta from the emitters: [M, E, 2] from every emitter,
        or [P, K, 2] from emitter[p] each (emitter [P])."""
        pick = (lambda t: t) if emitter is None else (lambda t: t[emitter][:, None])  # noqa: E731
        delta = delta.to(torch.float32)
        cos_yaw, sin_yaw = pick(self.cos_yaw), pick(self.sin_yaw)
        along = delta[..., 0] * cos_yaw + delta[..., 1] * sin_yaw
        across = -delta[..., 0] * sin_yaw + delta[..., 1] * cos_yaw
        return pick(self.amplitude) * torch.exp(-0.5 * ((along / pick(self.sigma_l)) ** 2
                                                        + (across / pick(self.sigma_w)) ** 2))

    def reach(self) -> torch.Tensor:
        """[E] metres beyond which an emitter's footprint is negligible (`_REACH_SIGMAS` of its larger sigma)."""
        return _REACH_SIGMAS * torch.maximum(self.sigma_w, self.sigma_l).double()


def _background(local: torch.Tensor, k: torch.Tensor, a_cos: torch.Tensor, a_sin: torch.Tensor) -> torch.Tensor:
    """The background field at offsets local [M, 2] (float64) from the sample's reference point."""
    arg = (local @ k.T).float()
    return torch.cos(arg) @ a_cos - torch.sin(arg) @ a_sin


class SyntheticBev(BevSource):
    """Renders patches of the synthetic world from `root/bev/world.npz` (model in the module docstring)."""

    def __init__(self, root: str | Path, patch_size: int | None = None, resolution: float | None = None):
        self.path = Path(root) / "bev" / "world.npz"
        if not self.path.is_file():
            raise MissingFileError(f"synthetic BEV world file {self.path} does not exist")
        with np.load(self.path, allow_pickle=False) as data:
            self.world = {key: data[key] for key in data.files}
        super().__init__(patch_size or int(self.world["patch_size"]), resolution or float(self.world["resolution"]))
        self.index = {str(t): i for i, t in enumerate(self.world["sample_token"])}
        self._fields: OrderedDict[int, _SampleField] = OrderedDict()

    def _sample_index(self, sample_token: str) -> int:
        if sample_token not in self.index:
            raise KeyError(f"{self.path}: unknown sample token {sample_token!r}")
        return self.index[sample_token]

    def emitter_features(self, sample_index: int) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
        """Per-emitter shape [E, 64] and heat [E, 32] vectors of a sample, and its background stream."""
        w = self.world
        lo, hi = w["emitter_offsets"][sample_index], w["emitter_offsets"][sample_index + 1]
        inst, cls = w["emitter_instance"][lo:hi], w["emitter_class"][lo:hi].astype(np.int64)
        e = hi - lo
        rng = np.random.default_rng([int(w["seed"]), 2, sample_index])
        angle = float(w["signature_drift_per_s"]) * float(w["sample_time"][sample_index])
        real = inst >= 0
        shape = rng.normal(size=(e, SHAPE_CHANNELS))  # fresh signatures for false evidence
        shape[real] = (math.cos(angle) * w["signature_base"][inst[real]]
                       + math.sin(angle) * w["signature_drift"][inst[real]])
        shape += rng.normal(0.0, float(w["signature_noise"]), size=shape.shape)
        heat = np.zeros((e, HEAT_CHANNELS))
        group = np.arange(HEAT_GROUP)
        rows = np.arange(e)[:, None]
        heat[rows, cls[:, None] * HEAT_GROUP + group] = np.where(real, 1.0, 0.5)[:, None]
        other = rng.integers(0, len(TRACKING_CLASSES), size=e)
        fake = ~real
        heat[rows[fake], other[fake, None] * HEAT_GROUP + group] += rng.uniform(0.0, 0.5, size=(int(fake.sum()), 1))
        heat[:, len(TRACKING_CLASSES) * HEAT_GROUP:] = 1.0
        heat *= 1.0 + rng.normal(0.0, float(w["heat_noise"]), size=heat.shape)
        return shape, heat, rng

    def _field(self, sample_index: int) -> "_SampleField":
        """The emitters and background of a sample as tensors (drawn once, `_SAMPLE_CACHE` samples kept)."""
        field = self._fields.get(sample_index)
        if field is not None:
            self._fields.move_to_end(sample_index)
            return field
        w = self.world
        lo, hi = w["emitter_offsets"][sample_index], w["emitter_offsets"][sample_index + 1]
        shape_vec, heat_vec, rng = self.emitter_features(sample_index)
        wl = torch.from_numpy(w["emitter_wl"][lo:hi])
        yaw = torch.from_numpy(w["emitter_yaw"][lo:hi])
        # Background phases: float64 at a fixed reference point of the sample plus float32 offsets from it.
        reference = torch.from_numpy(w["emitter_xy"][lo:hi].mean(0) if hi > lo else np.zeros(2))
        field = _SampleField(
            xy=torch.from_numpy(w["emitter_xy"][lo:hi]), cos_yaw=torch.cos(yaw), sin_yaw=torch.sin(yaw),
            sigma_w=wl[:, 0] / 4 + 0.25, sigma_l=wl[:, 1] / 4 + 0.25,
            amplitude=torch.from_numpy(w["emitter_amplitude"][lo:hi]),
            shape_vec=torch.from_numpy(shape_vec).float(), heat_vec=torch.from_numpy(heat_vec).float(),
            reference=reference, shape_background=self._background_waves(rng, reference, SHAPE_CHANNELS),
            heat_background=self._background_waves(rng, reference, HEAT_CHANNELS))
        self._fields[sample_index] = field
        if len(self._fields) > _SAMPLE_CACHE:
            self._fields.popitem(last=False)
        return field

    def values_at(self, sample_token: str, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """shape [M, 64] and heat [M, 32] (float32) of the rendered maps at global points [M, 2]."""
        field = self._field(self._sample_index(sample_token))
        points = torch.as_tensor(points, dtype=torch.float64, device=CPU).reshape(-1, 2)
        return self._render(field, field.footprint(points[:, None, :] - field.xy[None]), points)

    def _render(self, field: "_SampleField", weight: torch.Tensor, points: torch.Tensor):
        """shape and heat at points [M, 2] from the emitters' footprint weights [M, E] there."""
        local = points - field.reference
        return (weight @ field.shape_vec + _background(local, *field.shape_background),
                weight @ field.heat_vec + _background(local, *field.heat_background))

    def _background_waves(self, rng: np.random.Generator, reference: torch.Tensor, channels: int):
        """(k [m, 2], a_cos [m, C], a_sin [m, C]) of a smooth random field at reference + local, std
        background_noise per channel (random Fourier features, `_background`).

        The phase k . p is split into k . reference (float64, folded into a_cos, a_sin here) and k . local.
        """
        m = _BACKGROUND_WAVES
        direction = rng.uniform(0.0, 2 * np.pi, size=m)
        wavenumber = 2 * np.pi / rng.uniform(1.5, 8.0, size=m)
        k = torch.from_numpy(wavenumber[:, None] * np.stack([np.cos(direction), np.sin(direction)], axis=1))
        amplitude = rng.normal(size=(m, channels)) * math.sqrt(2.0 / m) * float(self.world["background_noise"])
        shift = torch.from_numpy(rng.uniform(0.0, 2 * np.pi, size=(m, channels))) + (k @ reference)[:, None]
        return k, (torch.from_numpy(amplitude) * torch.cos(shift)).float(), \
            (torch.from_numpy(amplitude) * torch.sin(shift)).float()

    def patches(self, sample_token: str, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The patches at xy [N, 2]; each patch's footprint weights are computed for the emitters within
        reach of it only (`_SampleField.reach`), the others' are below 3e-18 of their amplitude there."""
        points = self.patch_points(xy)
        n, s = points.shape[0], self.patch_size
        field = self._field(self._sample_index(sample_token))
        points = points.reshape(n, s * s, 2)
        centre = points.mean(1)
        half_diagonal = (s - 1) / 2 * self.resolution * math.sqrt(2.0)
        near = torch.nonzero((centre[:, None, :] - field.xy[None]).norm(dim=2) <= field.reach()[None] + half_diagonal)
        patch, emitter = near[:, 0], near[:, 1]
        weight = torch.zeros(n, s * s, len(field.xy), dtype=field.amplitude.dtype, device=CPU)
        weight[patch, :, emitter] = field.footprint(points[patch] - field.xy[emitter][:, None, :], emitter)
        shape, heat = self._render(field, weight.reshape(n * s * s, len(field.xy)), points.reshape(-1, 2))
        shape = shape.reshape(n, s, s, SHAPE_CHANNELS).permute(0, 3, 1, 2).contiguous()
        heat = heat.reshape(n, s, s, HEAT_CHANNELS).permute(0, 3, 1, 2).contiguous()
        return shape, heat

    def render_map(self, sample_token: str, origin: tuple[float, float], height: int, width: int,
                   resolution: float, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Full maps shape [64, H, W], heat [32, H, W] on the grid of the MapBev format (for export)."""
        i, j = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-math.sin(yaw), math.cos(yaw)])
        points = np.asarray(origin, dtype=np.float64) + resolution * (j[..., None] * u + i[..., None] * v)
        shape, heat = self.values_at(sample_token, torch.from_numpy(points.reshape(-1, 2)))
        return (shape.T.reshape(SHAPE_CHANNELS, height, width).numpy(),
                heat.T.reshape(HEAT_CHANNELS, height, width).numpy())
