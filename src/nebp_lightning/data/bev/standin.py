"""A stand-in for a detector's frozen backbone and head: the interface `scripts/export_bev.py` expects.

`StandInBackbone(points)` maps one LiDAR sweep, points [N, 5] float32 (x, y, z, intensity, ring or time lag) in
the LIDAR_TOP sensor frame, to (feature_map [C_s, H, W], heat_map [C_h, H, W]), as a CenterPoint-style
detector does: the points are scattered into pillars of a BEV grid (per cell: log point count, mean and
maximum height, mean intensity), a couple of convolutions make the feature map and a 1 x 1 convolution with
a sigmoid the heat map. Its weights are random (drawn from `seed`), so its maps mean nothing; it exists to
run and test the export path end to end without a trained detector.

Map geometry in the sensor frame, declared as attributes the exporter reads: `resolution` (m per cell) and
`origin` (sensor-frame x, y of the centre of cell [0, 0]); column j runs along the sensor's x axis and row i
along its y axis, so cell [i, j] is centred at origin + (j, i) * resolution (the layout of mmdetection3d's and
OpenPCDet's BEV maps). `heat_layout` names the heat channels (None: unknown).
"""

from __future__ import annotations

import torch
from torch import nn

PILLAR_FEATURES = 4  # log(1 + count), mean z, max z, mean intensity / 255


class StandInBackbone(nn.Module):
    """Pillar scatter + convolutions with random weights (module docstring). shape_channels C_s, heat_channels
    C_h; a square grid of half side `extent` metres around the sensor at `resolution` m per cell."""

    def __init__(self, shape_channels: int = 64, heat_channels: int = 32, resolution: float = 0.6,
                 extent: float = 54.0, hidden: int = 16, seed: int = 0,
                 heat_layout: tuple[str, ...] | list[str] | None = None) -> None:
        super().__init__()
        if heat_layout is not None and len(heat_layout) != heat_channels:
            raise ValueError(f"StandInBackbone: heat_layout has {len(heat_layout)} entries for {heat_channels} "
                             f"heat channels")
        self.resolution = float(resolution)
        self.cells = round(2 * extent / resolution)
        self.origin = (-extent + resolution / 2, -extent + resolution / 2)
        self.heat_layout = tuple(heat_layout) if heat_layout is not None else None
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encode = nn.Sequential(
                nn.Conv2d(PILLAR_FEATURES, hidden, 3, padding=1), nn.ReLU(),
                nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(),
                nn.Conv2d(hidden, shape_channels, 1))
            self.head = nn.Conv2d(shape_channels, heat_channels, 1)

    def pillars(self, points: torch.Tensor) -> torch.Tensor:
        """[PILLAR_FEATURES, H, W] per-cell statistics of the points (zeros in empty cells)."""
        n, h = self.cells, self.cells
        corner = torch.tensor(self.origin, dtype=points.dtype, device=points.device) - self.resolution / 2
        ij = torch.floor((points[:, :2] - corner) / self.resolution).long()  # (column, row)
        inside = ((ij >= 0) & (ij < n)).all(dim=1)
        cell = ij[inside, 1] * n + ij[inside, 0]
        z, intensity = points[inside, 2], points[inside, 3] / 255.0
        count = torch.zeros(n * h, dtype=points.dtype, device=points.device).index_add_(0, cell, torch.ones_like(z))
        mean_z = torch.zeros_like(count).index_add_(0, cell, z) / count.clamp(min=1)
        max_z = torch.zeros_like(count).scatter_reduce_(0, cell, z, reduce="amax", include_self=False)
        mean_i = torch.zeros_like(count).index_add_(0, cell, intensity) / count.clamp(min=1)
        return torch.stack([torch.log1p(count), mean_z, max_z, mean_i]).reshape(PILLAR_FEATURES, h, n)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.encode(self.pillars(points)[None])
        return features[0], torch.sigmoid(self.head(features))[0]


def stand_in(shape_channels: int = 64, heat_channels: int = 32, resolution: float = 0.6, extent: float = 54.0,
             seed: int = 0) -> StandInBackbone:
    """The factory `scripts/export_bev.py --backbone nebp_lightning.data.bev.standin:stand_in` calls."""
    return StandInBackbone(shape_channels, heat_channels, resolution, extent, seed=seed)
