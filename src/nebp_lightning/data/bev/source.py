"""BEV sources: where the shape and heat patches of paper Sec. III-B (eqs. D1, D2) come from.

Patch layout (every BevSource): `patches(sample_token, xy)` with xy [N, 2] global positions returns
(shape [N, C_s, S, S], heat [N, C_h, S, S]) float32. The patch is aligned with the global axes: cell
[r, c] is centred at xy + ((c - (S - 1) / 2) * resolution, (r - (S - 1) / 2) * resolution), i.e. columns
run along global x and rows along global y. N may be 0.
"""

from __future__ import annotations

from collections import OrderedDict

import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError, UserError

SHAPE_CHANNELS = 64
HEAT_CHANNELS = 32
HEAT_GROUP = 4  # heat channels per tracking class; the last 4 channels are objectness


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


