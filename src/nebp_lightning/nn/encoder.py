"""The encoder D of eqs. (D1), (D2): BEV patches to shape and heat features."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import torch
from torch import nn

from nebp_lightning.data.bev import DEFAULT_HEAT_LAYOUT, aligned_channels, class_aligned_heat
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.mlp import mlp


class PatchEncoder(nn.Module):
    """Two 3x3 convolutions (the second with stride 2) and an MLP: [N, C, S, S] -> [N, out_dim].

    statistics=True (not in the paper) also hands the MLP each input channel's maximum and mean over the
    patch: whether a heatmap peaks anywhere in the patch is what tells a false alarm from an object, and two
    small convolutions reach that statistic only after many optimizer steps.
    """

    def __init__(self, in_channels: int, patch_size: int, out_dim: int, conv_channels: Sequence[int] = (32, 32),
                 hidden: Sequence[int] = (128,), negative_slope: float = 0.01, name: str = "patch",
                 statistics: bool = False):
        super().__init__()
        if len(conv_channels) != 2:
            raise ConfigError(f"{name} encoder: conv_channels must list the two convolution widths, "
                              f"got {list(conv_channels)}")
        if patch_size < 1:
            raise ConfigError(f"{name} encoder: patch_size must be positive, got {patch_size}")
        self.name, self.in_channels, self.patch_size = name, int(in_channels), int(patch_size)
        self.statistics = bool(statistics)
        c1, c2 = (int(c) for c in conv_channels)
        self.conv = nn.Sequential(
            nn.Conv2d(self.in_channels, c1, kernel_size=3, padding=1), nn.LeakyReLU(negative_slope),
            nn.Conv2d(c1, c2, kernel_size=3, stride=2, padding=1), nn.LeakyReLU(negative_slope),
            nn.Flatten(),
        )
        reduced = (self.patch_size + 1) // 2
        pooled = 2 * self.in_channels if self.statistics else 0
        self.mlp = mlp(c2 * reduced * reduced + pooled, hidden, out_dim, negative_slope)

    def forward(self, patch: torch.Tensor) -> torch.Tensor:
        expected = [self.in_channels, self.patch_size, self.patch_size]
        if patch.dim() != 4 or list(patch.shape[1:]) != expected:
            raise ValueError(f"{self.name}_patch must have shape [N, {', '.join(map(str, expected))}], "
                             f"got {list(patch.shape)}")
        trunk = self.conv(patch)
        if self.statistics:
            trunk = torch.cat([trunk, patch.amax(dim=(2, 3)), patch.mean(dim=(2, 3))], dim=1)
        return self.mlp(trunk)


@dataclass(frozen=True)
class BevInputs:
    """What the networks learn of the data only at run time (`BevSource`): whether it has BEV maps, the channels of
    its feature map (shape) and heatmap (heat), and the heat layout (the name of each heat channel, None unknown).
    The defaults are the synthetic world's."""

    available: bool = True
    shape_channels: int = 64
    heat_channels: int = 32
    heat_layout: tuple[str, ...] | None = DEFAULT_HEAT_LAYOUT


BEV_MAPS = ("shape", "heat")


class BevEncoder(nn.Module):
    """The trainable part of D in eqs. (D1)/(D2), after the detector's (frozen, offline) backbone.

    shape_patch [N, shape_channels, S, S] (BEV feature map) -> shape [N, shape_dim];
    heat_patch [N, heat_channels, S, S] (BEV heatmap) -> heat [N, heat_dim].
    maps: the maps encoded (a map not listed has no trunk and gives None). The paper specifies "two
    convolution layers followed by an MLP" without saying whether the two maps share them; here each map has its
    own trunk, because the feature map (geometry) and the heatmap (class presence) have unrelated channels.
    statistics: see PatchEncoder. heat_class_aligned=True (not in the paper) reorders every heat patch's channel
    groups so that the group of the patch's class comes first (`data.bev.class_aligned_heat`): the encoder reads
    the evidence for the class a box claims at the same channels for every class; a ConfigError unless every
    tracking class owns the same number of heat channels of `bev.heat_layout`.
    bev (keyword, from the data at run time): the input widths and the heat layout.
    """

    def __init__(self, maps: Sequence[Literal["shape", "heat"]] = BEV_MAPS, patch_size: int = 8, shape_dim: int = 64,
                 heat_dim: int = 32, conv_channels: Sequence[int] = (32, 32), hidden: Sequence[int] = (128,),
                 statistics: bool = False, heat_class_aligned: bool = False, negative_slope: float = 0.01, *,
                 bev: BevInputs = BevInputs()):
        super().__init__()
        unknown = [name for name in maps if name not in BEV_MAPS]
        if unknown:
            raise ConfigError(f"model.networks.encoder.maps: {unknown[0]!r} is not a BEV map; known: {list(BEV_MAPS)}")
        self.shape = (PatchEncoder(bev.shape_channels, patch_size, shape_dim, conv_channels, hidden, negative_slope,
                                   name="shape", statistics=statistics) if "shape" in maps else None)
        self.heat = (PatchEncoder(bev.heat_channels, patch_size, heat_dim, conv_channels, hidden, negative_slope,
                                  name="heat", statistics=statistics) if "heat" in maps else None)
        self.dims = {name: int(dim) for name, dim in (("shape", shape_dim), ("heat", heat_dim)) if name in maps}
        self.heat_class_aligned = bool(heat_class_aligned) and self.heat is not None
        self.heat_layout = None if bev.heat_layout is None else tuple(str(name) for name in bev.heat_layout)
        if self.heat_class_aligned:
            aligned_channels(self.heat_layout)

    def forward(self, shape_patch: torch.Tensor | None, heat_patch: torch.Tensor | None,
                class_index: torch.Tensor | None = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(shape, heat) features of the patches, None for a map not encoded. class_index [N]: each patch's
        tracking class (index into TRACKING_CLASSES), needed with heat_class_aligned."""
        if self.heat_class_aligned and heat_patch is not None:
            if class_index is None:
                raise ValueError("heat_class_aligned: encode needs the class index of every heat patch")
            heat_patch = class_aligned_heat(heat_patch, class_index, self.heat_layout)
        return self._encode(self.shape, shape_patch, "shape"), self._encode(self.heat, heat_patch, "heat")

    @staticmethod
    def _encode(trunk: PatchEncoder | None, patch: torch.Tensor | None, name: str) -> torch.Tensor | None:
        if trunk is None:
            return None
        if patch is None:
            raise ValueError(f"BevEncoder: {name}_patch is None, but the {name} map is encoded "
                             f"(data without BEV maps builds the networks with BevInputs(available=False))")
        weight = trunk.mlp[0].weight
        return trunk(patch.to(dtype=weight.dtype, device=weight.device))
