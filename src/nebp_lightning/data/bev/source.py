"""BEV sources: where the shape and heat patches of paper Sec. III-B (eqs. D1, D2) come from.

Patch layout (every BevSource): `patches(sample_token, xy)` with xy [N, 2] global positions returns
(shape [N, C_s, S, S], heat [N, C_h, S, S]) float32. The patch is aligned with the global axes: cell
[r, c] is centred at xy + ((c - (S - 1) / 2) * resolution, (r - (S - 1) / 2) * resolution), i.e. columns
run along global x and rows along global y. N may be 0.
"""

from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache

import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError, UserError

SHAPE_CHANNELS = 64  # the synthetic world's default widths (`data.synthetic.bev_shape_channels`, ...)
HEAT_CHANNELS = 32
HEAT_GROUP = 4  # heat channels per tracking class at the default width; the last 4 channels are objectness
OBJECTNESS = "objectness"
BACKGROUND = "background"


class BevMapError(UserError, ValueError):
    """A BEV map file that does not follow the format of this module."""


def synthetic_heat_layout(heat_channels: int) -> tuple[str, ...]:
    """The synthetic world's heat layout for C_h channels: g = C_h // (tracking classes + 1) channels per
    tracking class in TRACKING_CLASSES order, then g objectness channels, the rest background only (g = 4 at
    the default 32 channels, no background channel)."""
    group = int(heat_channels) // (len(TRACKING_CLASSES) + 1)
    if group < 1:
        raise ConfigError(f"data.synthetic.bev_heat_channels={heat_channels}: the synthetic heat map needs at least "
                          f"{len(TRACKING_CLASSES) + 1} channels (one per tracking class and one objectness)")
    layout = [name for name in TRACKING_CLASSES for _ in range(group)] + [OBJECTNESS] * group
    return tuple(layout + [BACKGROUND] * (int(heat_channels) - len(layout)))


DEFAULT_HEAT_LAYOUT = synthetic_heat_layout(HEAT_CHANNELS)


@lru_cache(maxsize=16)
def aligned_channels(heat_layout: tuple[str, ...] | None) -> torch.Tensor:
    """[tracking classes, C_h]: row c lists the heat channels in the order class_aligned_heat gives a patch of
    class c: the channels of class c (channel order kept), then the other tracking classes' channels in
    TRACKING_CLASSES order, then every other channel in channel order. A ConfigError unless every tracking
    class owns the same number of channels (else "channel k" would mean a different thing per class)."""
    owned = {name: [k for k, entry in enumerate(heat_layout or ()) if entry == name] for name in TRACKING_CLASSES}
    counts = {len(channels) for channels in owned.values()}
    if heat_layout is None or len(counts) != 1 or 0 in counts:
        raise ConfigError(f"model.networks.encoder.heat_class_aligned=true needs a heat layout in which every tracking "
                          f"class owns the same number of channels; the BEV heat layout is {heat_layout}")
    rest = [k for k, entry in enumerate(heat_layout) if entry not in owned]
    return torch.tensor([owned[c] + [k for other in TRACKING_CLASSES if other != c for k in owned[other]] + rest
                         for c in TRACKING_CLASSES], dtype=torch.long)


_ALIGNED_CHANNELS_ON: dict[tuple, torch.Tensor] = {}  # aligned_channels of each (layout, device) used


def class_aligned_heat(heat: torch.Tensor, class_index: torch.Tensor,
                       heat_layout: tuple[str, ...] | None = DEFAULT_HEAT_LAYOUT) -> torch.Tensor:
    """heat [N, C_h, S, S] with each row's channels reordered for its class c = class_index[n] by
    `aligned_channels(heat_layout)`: the channels of class c first, then the other tracking classes' channels
    in TRACKING_CLASSES order, then the rest (at the synthetic default: group c, channels 4c..4c+3, first and
    the objectness channels 28..31 last). A network then reads "the evidence for the class this box claims" at
    fixed channels, whatever the class (not in the paper; the NEBP+ switch
    `model.networks.encoder.heat_class_aligned`)."""
    num_classes = len(TRACKING_CLASSES)
    heat_layout = None if heat_layout is None else tuple(heat_layout)
    width = len(heat_layout) if heat_layout is not None else None
    if heat.dim() != 4 or (width is not None and heat.shape[1] != width):
        raise ValueError(f"class_aligned_heat needs heat patches [N, {width}, S, S] (the heat layout's width), "
                         f"got {list(heat.shape)}")
    if class_index.shape != heat.shape[:1]:
        raise ValueError(f"class_aligned_heat needs one class index per patch ({heat.shape[0]}), got "
                         f"{list(class_index.shape)}")
    # checked on the CPU only: on a GPU the check would wait for the device at every encode (the indices come
    # from `nn.features.class_indices` there)
    if len(class_index) and class_index.device.type == "cpu" and not (
            0 <= int(class_index.min()) and int(class_index.max()) < num_classes):
        raise ValueError(f"class_aligned_heat: class indices must lie in [0, {num_classes}), got "
                         f"{class_index.min().item()}..{class_index.max().item()}")
    channels = _ALIGNED_CHANNELS_ON.get((heat_layout, heat.device))
    if channels is None:
        channels = _ALIGNED_CHANNELS_ON[(heat_layout, heat.device)] = aligned_channels(heat_layout).to(heat.device)
    index = torch.index_select(channels, 0, class_index.to(heat.device).long())  # [N, C_h]
    return heat.gather(1, index[:, :, None, None].expand_as(heat))


# The maps are numpy arrays: patches are computed on the CPU (the enhancer moves them to the networks' device).
CPU = torch.device("cpu")

class BevSource:
    """Where shape and heat patches come from. Subclasses implement `patches` and declare the widths of their
    maps: shape_channels C_s, heat_channels C_h and heat_layout (one entry per heat channel: the tracking
    class whose evidence it carries, or another name such as "objectness" for a channel tied to no tracking
    class; None: unknown)."""

    has_features: bool = True
    shape_channels: int
    heat_channels: int
    heat_layout: tuple[str, ...] | None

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
    shape_channels, heat_channels, heat_layout = 0, 0, None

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


