"""What every neural architecture in the tracker's loop shares: the BEV encoder, the features, the output.

`EnhancementNetworks` is the interface `FrameEnhancer` and `NebpPlusModule` use: `encode`, `po_features`,
`measurement_features`, `forward(beta, xi, po, meas, pair_mask) -> Enhanced`, the switches `use_affinity` /
`use_false_alarm`, `init_near_bp` and `fusion_weights`. NEBP+ (`NebpPlusNetworks`) and NEBP
(`NebpNetworks`) implement it. Each is built from components (the BEV encoder, the networks of the coefficients),
each component a factory that the networks call with what only the data tells at run time; the config
`model.networks` names the class by its `_target_` and `NebpPlusModule` calls the factory it makes with the
keyword arguments `bev` (`BevInputs`) and `u` (the weight of L_F2). A constructor's keyword-only parameters are
these run-time values, the others its config keys (`nebp_lightning.schema` checks the config so).
"""

from __future__ import annotations

import difflib
import warnings
from typing import Callable, Mapping, NamedTuple, Sequence

import torch
from torch import nn

from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.encoder import BEV_MAPS, BevEncoder, BevInputs
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, class_indices


class Enhanced(NamedTuple):
    beta_enh: torch.Tensor  # [I, J+1]
    xi_enh: torch.Tensor  # [J]
    f_rho: torch.Tensor  # [I, J], 0 outside the scored pairs (`scored_pairs`) or with the affinity coefficient off
    f_omega: torch.Tensor  # [J], 1 with the false-alarm coefficient off
    f_omega_logit: torch.Tensor | None  # [J] pre-sigmoid f_omega, None when it is off
    f_rho_missed: torch.Tensor | None = None  # [I] NEBP's correction of beta_i(0) (pre-relu); None for NEBP+


# the widths of the features that need no encoder: the MMSE estimate (x, y, vx, vy) and the box (w, l, h)
FEATURE_DIMS = {"motion": 4, "box": 3}


def build_encoder(encoder: Callable[..., BevEncoder] | None, bev: BevInputs, used: bool,
                  name: str) -> BevEncoder | None:
    """The BEV encoder from its factory, None without one, without a network reading it (`used`) or, with a
    warning, on a data set without BEV maps."""
    if encoder is None or not used:
        return None
    if not bev.available:
        warnings.warn(f"{name}: the data set has no BEV feature maps; the shape and heat features are switched "
                      "off", stacklevel=3)
        return None
    return encoder(bev=bev)


def feature_dims(encoder: BevEncoder | None) -> dict[str, int]:
    """The width of every feature the networks' inputs provide: motion, box and the maps the encoder encodes."""
    return {**FEATURE_DIMS, **(encoder.dims if encoder is not None else {})}


def provided(requested: Sequence[str], known: Sequence[str], dims: Mapping[str, int], bev: BevInputs,
             key: str) -> tuple[str, ...]:
    """The features of `requested` (a config list, `key` names it) in the order of `known`: a ConfigError for a
    name not in `known`; a BEV feature the encoder does not give (`dims`) is left out on a data set without BEV
    maps (`build_encoder` warned) and a ConfigError on one with them (the encoder is null or lacks the map)."""
    unknown = [name for name in requested if name not in known]
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), known, n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ConfigError(f"{key}: {unknown[0]!r} is not one of {list(known)}{hint}")
    missing = [name for name in known if name in requested and name in BEV_MAPS and name not in dims]
    if missing and bev.available:
        raise ConfigError(f"{key} lists {missing[0]}, which model.networks.encoder does not encode (it is null or "
                          f"its maps leave {missing[0]} out)")
    return tuple(name for name in known if name in requested and name not in missing)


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


def check_affinity_pairs(value: str, key: str = "model.networks.affinity.pairs") -> str:
    if value not in AFFINITY_PAIRS:
        raise ConfigError(f"{key} must be one of {list(AFFINITY_PAIRS)}, got {value!r}")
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

    Subclasses set `encoder`, `use_affinity`, `use_false_alarm` and implement `forward` and `output_layers`.
    """

    encoder: BevEncoder | None
    use_affinity: bool
    use_false_alarm: bool
    # True: the networks treat every PO-measurement pair and every measurement on its own, so one call on the
    # stacked classes of a frame equals one call per class (`MultiClassTracker` then steps all classes at once)
    all_classes_at_once: bool = False
    # where f_rho is computed and L_A is taken (`scored_pairs`); relu(f_rho) enhances the gated pairs only
    affinity_pairs: str = "gated"

    def encode(self, shape_patch: torch.Tensor | None, heat_patch: torch.Tensor | None,
               class_index: torch.Tensor | None = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Shape and heat features from BEV patches (eqs. D1, D2, `BevEncoder`); None for a feature that is off.
        class_index [N]: each patch's tracking class, needed with the encoder's heat_class_aligned."""
        if self.encoder is None:
            return None, None
        return self.encoder(shape_patch, heat_patch, class_index)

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
