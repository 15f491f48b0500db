"""The NEBP+ networks as the tracker's enhancement hook (paper Sec. III-C), frame by frame.

`FrameEnhancer` builds the per-class hooks of one frame: the PO features (MMSE estimate after prediction,
box stored at birth, BEV patch of the previous frame at the previous estimate, eq. D1), the measurement
features (the measurement, its box, its BEV patch of the current frame, eq. D2), the networks' coefficients
and the enhanced messages. With `record=True` it keeps what the losses need.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from nebp_lightning.bp.tracker import StepContext
from nebp_lightning.data.bev import HEAT_CHANNELS, SHAPE_CHANNELS, BevSource, MapBev, NoBev, SyntheticBev
from nebp_lightning.nn.nebp_plus import Enhanced, NebpPlusNetworks


def make_bev_source(bev: str | None, dataroot: str | Path | None) -> BevSource:
    """The BEV source of a data config: 'synthetic' (rendered from the generated world), 'none'/None, or a
    directory of exported maps."""
    if bev in (None, "none", "None", ""):
        return NoBev()
    if bev == "synthetic":
        if dataroot is None:
            raise ValueError("data.bev=synthetic needs the synthetic data root")
        return SyntheticBev(dataroot)
    return MapBev(bev)


@dataclass
class Record:
    """One class in one frame: what the hook saw and what the networks said."""

    class_name: str
    context: StepContext
    out: Enhanced


class FrameEnhancer:
    """Per-class enhancement hooks for one frame (sample_token) following prev_sample_token."""

    def __init__(self, networks: NebpPlusNetworks, bev: BevSource, sample_token: str,
                 prev_sample_token: str | None, record: bool = False) -> None:
        self.networks, self.bev = networks, bev
        self.sample_token, self.prev_sample_token = sample_token, prev_sample_token
        self.records: list[Record] | None = [] if record else None
        self.dtype = next(networks.parameters()).dtype if any(True for _ in networks.parameters()) else torch.float32

    def _patches(self, sample_token: str | None, xy: torch.Tensor):
        if self.networks.encoder is None or not self.bev.has_features:
            return None, None
        if sample_token is None or len(xy) == 0:  # no previous frame (scene start): no legacy PO needs one
            size = self.bev.patch_size
            return (torch.zeros(len(xy), SHAPE_CHANNELS, size, size), torch.zeros(len(xy), HEAT_CHANNELS, size, size))
        return self.bev.patches(sample_token, xy.detach().to(torch.float32))

    def hook(self, class_name: str):
        def enhance(ctx: StepContext) -> tuple[torch.Tensor, torch.Tensor]:
            nets = self.networks
            po = nets.po_features(ctx.predicted_estimate[:, :4].detach().to(self.dtype),
                                  ctx.legacy.birth_box.to(self.dtype),
                                  *self._patches(self.prev_sample_token, ctx.legacy.estimate[:, :2]))
            meas = nets.measurement_features(_as_dtype(ctx.detections, self.dtype),
                                             *self._patches(self.sample_token, ctx.detections.z[:, :2]))
            out = nets(ctx.messages.beta, ctx.xi, po, meas, ctx.pair_mask)
            if self.records is not None:
                self.records.append(Record(class_name, ctx, out))
            return out.beta_enh, out.xi_enh

        return enhance

    def hooks(self, class_names) -> dict:
        return {name: self.hook(name) for name in class_names}


def _as_dtype(detections, dtype):
    from nebp_lightning.data.frames import ClassDetections

    return ClassDetections(**{k: (v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
                              for k, v in vars(detections).items()})
