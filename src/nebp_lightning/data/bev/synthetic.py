"""SyntheticBev: patches of the synthetic world's BEV maps, rendered on demand from `root/bev/world.npz`
(written by nebp_lightning.data.synthetic).

Each emitter (object, false alarm, duplicate) of a sample adds a feature vector times a Gaussian footprint of
its size (standard deviations length / 4 + 0.25 m and width / 4 + 0.25 m along and across its heading),
scaled by its amplitude (weak for occluded objects and false evidence), on top of a smooth random background
field (random Fourier features, std background_noise per channel).
- shape: an object's C_s-d appearance signature cos(w t) b_i + sin(w t) d_i (b_i, d_i orthogonal,
  unit-variance channels; w = signature_drift_per_s; t the sample time in its scene), persistent and
  slowly drifting, plus per-frame noise N(0, signature_noise^2); false evidence gets a fresh random
  signature every frame (inconsistent).
- heat (`synthetic_heat_layout`, g = C_h // 8 channels a group): class evidence in channel group
  g c..g c + g - 1 of tracking class c (index into TRACKING_CLASSES) and objectness in the next g channels,
  each times (1 + N(0, heat_noise^2)); false evidence has half the class evidence and a random second class
  group; any channels after those carry the background field only. The default widths C_s = 64, C_h = 32
  (g = 4: objectness in channels 28..31) are the world file's unless it says otherwise
  (`data.synthetic.bev_shape_channels`, `bev_heat_channels`).
Values are a deterministic function of (seed, sample, position): repeated and overlapping queries agree.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nebp_lightning.data.bev.source import CPU, HEAT_CHANNELS, BevSource, synthetic_heat_layout
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import MissingFileError

_BACKGROUND_WAVES = 16
_SAMPLE_CACHE = 1024  # SyntheticBev keeps the emitters and background of this many samples (~25 kB each)
_REACH_SIGMAS = 9.0  # beyond this many standard deviations an emitter's footprint is below 3e-18 of its amplitude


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
        self.shape_channels = int(self.world["signature_base"].shape[1])
        # written only for a non-default width, so that the default world file is that of before the field
        self.heat_channels = int(self.world.get("heat_channels", HEAT_CHANNELS))
        self.heat_layout = synthetic_heat_layout(self.heat_channels)
        self._heat_group = self.heat_channels // (len(TRACKING_CLASSES) + 1)
        self.index = {str(t): i for i, t in enumerate(self.world["sample_token"])}
        self._fields: OrderedDict[int, _SampleField] = OrderedDict()

    def _sample_index(self, sample_token: str) -> int:
        if sample_token not in self.index:
            raise KeyError(f"{self.path}: unknown sample token {sample_token!r}")
        return self.index[sample_token]

    def emitter_features(self, sample_index: int) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
        """Per-emitter shape [E, C_s] and heat [E, C_h] vectors of a sample, and its background stream."""
        w = self.world
        lo, hi = w["emitter_offsets"][sample_index], w["emitter_offsets"][sample_index + 1]
        inst, cls = w["emitter_instance"][lo:hi], w["emitter_class"][lo:hi].astype(np.int64)
        e = hi - lo
        rng = np.random.default_rng([int(w["seed"]), 2, sample_index])
        angle = float(w["signature_drift_per_s"]) * float(w["sample_time"][sample_index])
        real = inst >= 0
        shape = rng.normal(size=(e, self.shape_channels))  # fresh signatures for false evidence
        shape[real] = (math.cos(angle) * w["signature_base"][inst[real]]
                       + math.sin(angle) * w["signature_drift"][inst[real]])
        shape += rng.normal(0.0, float(w["signature_noise"]), size=shape.shape)
        g, num_classes = self._heat_group, len(TRACKING_CLASSES)
        heat = np.zeros((e, self.heat_channels))
        group = np.arange(g)
        rows = np.arange(e)[:, None]
        heat[rows, cls[:, None] * g + group] = np.where(real, 1.0, 0.5)[:, None]
        other = rng.integers(0, num_classes, size=e)
        fake = ~real
        heat[rows[fake], other[fake, None] * g + group] += rng.uniform(0.0, 0.5, size=(int(fake.sum()), 1))
        heat[:, num_classes * g:(num_classes + 1) * g] = 1.0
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
            reference=reference, shape_background=self._background_waves(rng, reference, self.shape_channels),
            heat_background=self._background_waves(rng, reference, self.heat_channels))
        self._fields[sample_index] = field
        if len(self._fields) > _SAMPLE_CACHE:
            self._fields.popitem(last=False)
        return field

    def values_at(self, sample_token: str, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """shape [M, C_s] and heat [M, C_h] (float32) of the rendered maps at global points [M, 2]."""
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
        shape = shape.reshape(n, s, s, self.shape_channels).permute(0, 3, 1, 2).contiguous()
        heat = heat.reshape(n, s, s, self.heat_channels).permute(0, 3, 1, 2).contiguous()
        return shape, heat

    def render_map(self, sample_token: str, origin: tuple[float, float], height: int, width: int,
                   resolution: float, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Full maps shape [C_s, H, W], heat [C_h, H, W] on the grid of the MapBev format (for export)."""
        i, j = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-math.sin(yaw), math.cos(yaw)])
        points = np.asarray(origin, dtype=np.float64) + resolution * (j[..., None] * u + i[..., None] * v)
        shape, heat = self.values_at(sample_token, torch.from_numpy(points.reshape(-1, 2)))
        return (shape.T.reshape(self.shape_channels, height, width).numpy(),
                heat.T.reshape(self.heat_channels, height, width).numpy())

