"""What every neural architecture in the tracker's loop shares: the BEV encoder, the features, the output.

`EnhancementNetworks` is the interface `FrameEnhancer` and `NebpPlusModule` use: `encode`, `po_features`,
`measurement_features`, `forward(beta, xi, po, meas, pair_mask) -> Enhanced`, the switches `use_affinity` /
`use_false_alarm`, `init_near_bp` and `fusion_weights`. NEBP+ (`NebpPlusNetworks`) and NEBP
(`NebpNetworks`) implement it; `nn/architectures.py:build_networks` picks one by `model.architecture`.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple, Sequence

import torch
from torch import nn

from nebp_lightning.data.bev import DEFAULT_HEAT_LAYOUT, aligned_channels, class_aligned_heat
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.encoder import BevEncoder
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, class_indices


class Enhanced(NamedTuple):
    beta_enh: torch.Tensor  # [I, J+1]
    xi_enh: torch.Tensor  # [J]
    f_rho: torch.Tensor  # [I, J], 0 outside the scored pairs (`scored_pairs`) or with the affinity coefficient off
    f_omega: torch.Tensor  # [J], 1 with the false-alarm coefficient off
    f_omega_logit: torch.Tensor | None  # [J] pre-sigmoid f_omega, None when it is off
    f_rho_missed: torch.Tensor | None = None  # [I] NEBP's correction of beta_i(0) (pre-relu); None for NEBP+


def bev_switches(bev_available: bool, use_shape: bool, use_heat: bool, name: str) -> tuple[bool, bool]:
    """(use_shape, use_heat), both off with a warning on a data set without BEV maps."""
    if not bev_available and (use_shape or use_heat):
        warnings.warn(f"{name}: the data set has no BEV feature maps; the shape and heat features are switched "
                      "off", stacklevel=3)
        return False, False
    return bool(use_shape), bool(use_heat)


def check_messages(beta: torch.Tensor, po: PoFeatures, meas: MeasurementFeatures,
                   pair_mask: torch.Tensor | None) -> torch.Tensor:
    """Check beta [I, J+1] against the features; return pair_mask [I, J] (default: the pairs with beta > 0)."""
    if beta.dim() != 2 or beta.shape[0] != len(po) or beta.shape[1] != len(meas) + 1:
        raise ValueError(f"beta must have shape [I, J+1] = [{len(po)}, {len(meas) + 1}] for the given "
                         f"features, got {list(beta.shape)}")
    if pair_mask is None:
        return beta[:, 1:] > 0
    shape = (beta.shape[0], beta.shape[1] - 1)
    if pair_mask.shape != shape or pair_mask.dtype != torch.bool:
        raise ValueError(f"pair_mask must be a bool tensor of shape [{shape[0]}, {shape[1]}], got "
                         f"{pair_mask.dtype} {list(pair_mask.shape)}")
    return pair_mask


AFFINITY_PAIRS = ("gated", "all")


def check_affinity_pairs(value: str) -> str:
    if value not in AFFINITY_PAIRS:
        raise ConfigError(f"model.networks.affinity_pairs must be one of {list(AFFINITY_PAIRS)}, got {value!r}")
    return value


def scored_pairs(affinity_pairs: str, pair_mask: torch.Tensor, po_class: torch.Tensor | None = None,
                 meas_class: torch.Tensor | None = None) -> torch.Tensor:
    """[I, J] bool, the pairs whose affinity coefficient is computed and trained (L_A): the gated pairs
    (pair_mask) with affinity_pairs="gated"; with "all" every PO-measurement pair of one class (the paper's
    sums of L_A over i = 1..I, j = 1..J; NEBP's reference scores every pair of the class), the classes
    compared when both sides carry them (a step of all classes at once stacks them)."""
    if affinity_pairs == "gated":
        return pair_mask
    if po_class is None or meas_class is None:
        return torch.ones_like(pair_mask)
    return po_class[:, None] == meas_class[None, :]


def last_linear(module: nn.Module) -> nn.Linear:
    return [m for m in module.modules() if isinstance(m, nn.Linear)][-1]


class EnhancementNetworks(nn.Module):
    """The BEV encoder D (eqs. D1, D2) and the feature containers, shared by NEBP+ and NEBP.

    Subclasses set `use_affinity`, `use_false_alarm` and implement `forward` and `output_layers`.
    """

    use_affinity: bool
    use_false_alarm: bool
    # True: the networks treat every PO-measurement pair and every measurement on its own, so one call on the
    # stacked classes of a frame equals one call per class (`MultiClassTracker` then steps all classes at once)
    all_classes_at_once: bool = False
    # where f_rho is computed and L_A is taken (`scored_pairs`); relu(f_rho) enhances the gated pairs only
    affinity_pairs: str = "gated"

    def _build_encoder(self, use_shape: bool, use_heat: bool, shape_channels: int, heat_channels: int,
                       patch_size: int, shape_dim: int, heat_dim: int, conv_channels: Sequence[int],
                       hidden: Sequence[int], negative_slope: float, statistics: bool = False,
                       heat_class_aligned: bool = False) -> None:
        self.use_shape, self.use_heat = use_shape, use_heat
        self.heat_class_aligned = bool(heat_class_aligned) and use_heat
        # the synthetic default's layout until `set_heat_layout` gives the data's (NebpPlusModule does)
        self.heat_layout = DEFAULT_HEAT_LAYOUT if heat_channels == len(DEFAULT_HEAT_LAYOUT) else None
        self.encoder = (BevEncoder(use_shape, use_heat, shape_channels, heat_channels, patch_size, shape_dim,
                                   heat_dim, conv_channels, hidden, negative_slope, statistics)
                        if use_shape or use_heat else None)

    def set_heat_layout(self, heat_layout) -> None:
        """The heat layout of the data (`BevSource.heat_layout`); with heat_class_aligned a ConfigError naming
        it unless every tracking class owns the same number of channels (`data.bev.aligned_channels`)."""
        self.heat_layout = None if heat_layout is None else tuple(str(name) for name in heat_layout)
        if self.heat_class_aligned:
            aligned_channels(self.heat_layout)

    def encode(self, shape_patch: torch.Tensor | None, heat_patch: torch.Tensor | None,
               class_index: torch.Tensor | None = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Shape and heat features from BEV patches (eqs. D1, D2); None for a feature that is off.

        class_index [N]: each patch's tracking class (index into TRACKING_CLASSES), needed with
        heat_class_aligned, whose heat patches are reordered by `data.bev.class_aligned_heat` first."""
        if self.encoder is None:
            return None, None
        if self.heat_class_aligned and heat_patch is not None:
            if class_index is None:
                raise ValueError("heat_class_aligned: encode needs the class index of every heat patch")
            heat_patch = class_aligned_heat(heat_patch, class_index, self.heat_layout)
        return self.encoder(shape_patch if self.use_shape else None, heat_patch if self.use_heat else None)

    def po_features(self, motion: torch.Tensor, box: torch.Tensor, shape_patch: torch.Tensor | None = None,
                    heat_patch: torch.Tensor | None = None, class_name: str | None = None) -> PoFeatures:
        """PO features from the MMSE estimates [I, 4], the birth boxes [I, 3] and the patches of frame k-1
        (class_name: the POs' class, needed with heat_class_aligned)."""
        shape, heat = self.encode(shape_patch, heat_patch, class_indices(class_name, len(motion), motion.device))
        return PoFeatures(motion=motion, box=box, shape=shape, heat=heat)

    def measurement_features(self, detections: ClassDetections, shape_patch: torch.Tensor | None = None,
                             heat_patch: torch.Tensor | None = None,
                             class_name: str | None = None) -> MeasurementFeatures:
        """Measurement features from one class's detections and the patches of frame k at z_j (class_name fills
        the class, an input of D_Far only when switched on)."""
        shape, heat = self.encode(shape_patch, heat_patch,
                                  class_indices(class_name, len(detections), detections.z.device))
        return MeasurementFeatures.from_detections(detections, shape=shape, heat=heat, class_name=class_name)

    def coefficients(self, po: PoFeatures, meas: MeasurementFeatures, beta: torch.Tensor,
                     pair_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(f_rho [I, J], f_omega [J]): zeros outside pair_mask or with the affinity coefficient off, ones with
        the false-alarm coefficient off."""
        out = self(beta, beta.new_ones(len(meas)), po, meas, pair_mask)
        return out.f_rho, out.f_omega

    def enhance(self, beta: torch.Tensor, xi: torch.Tensor, po: PoFeatures, meas: MeasurementFeatures,
                pair_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(beta_enh, xi_enh, f_rho, f_omega), see `forward`."""
        out = self(beta, xi, po, meas, pair_mask)
        return out.beta_enh, out.xi_enh, out.f_rho, out.f_omega

    def output_layers(self) -> tuple[nn.Linear | None, nn.Linear | None]:
        """The last linear layers giving f_rho and the logit of f_omega (None where a coefficient is off)."""
        raise NotImplementedError

    def init_near_bp(self, affinity_bias: float, false_alarm_bias: float) -> None:
        """Start close to plain BP: relu(f_rho) ~ 0 (negative output bias), f_omega ~ 1 (positive logit bias)."""
        affinity, false_alarm = self.output_layers()
        for layer, bias in ((affinity, affinity_bias), (false_alarm, false_alarm_bias)):
            if layer is not None:
                nn.init.constant_(layer.bias, bias)

    def fusion_weights(self) -> dict[str, float]:
        """Learned weights worth logging ({} for an architecture without them)."""
        return {}
