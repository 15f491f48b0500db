"""The affinity network: affinity coefficients f_rho for PO-measurement pairs (paper Sec. III-B-2)."""

from __future__ import annotations

from typing import Literal, Mapping, Sequence

import torch
from torch import nn

from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import FEATURE_DIMS, check_affinity_pairs, provided
from nebp_lightning.nn.encoder import BevInputs
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, feature_scale
from nebp_lightning.nn.mlp import mlp

FEATURES = ("motion", "box", "shape", "heat")
SIMILARITIES = FEATURES + ("bp",)
DEFAULT_DIMS = {**FEATURE_DIMS, "shape": 64, "heat": 32}  # the features' widths with the default BevEncoder


class AffinityNetwork(nn.Module):
    """f_rho^{ij} = D_Aff(omega^{ij} . R^{ij}) for a sparse list of (PO i, measurement j) pairs.

    Differences L_m, L_b, L_s, L_h (PO feature minus measurement feature, paper Sec. III-B-2) go through
    D_m, D_b, D_s, D_h to the similarities R_m, R_b, R_s, R_h; R_BP is the BP message of the pair. D_w maps
    Omega (the concatenated differences, 4 + 3 + 64 + 32 = 103 values with every feature on) to the weights
    omega in (0, 1)^5 (sigmoid output); R = omega . [R_m, R_b, R_s, R_h, R_BP]; D_Aff(R) = f_rho.

    Where the paper is silent on scale: R_BP is the row-normalised message beta_hat^{ij} (in [0, 1]) rather
    than the raw beta_i(a^i = j), which spans orders of magnitude; L_m is divided by motion_scale (metres,
    m/s; the default 1 keeps the paper's raw difference) and L_b by box_scale (metres).

    features: the similarities used (Table II's rows differ in them; the order is always the paper's). A feature
    left out drops its difference from Omega, its network, its R term and its weight, so D_w has as many inputs
    as the differences used and as many outputs as similarities. pairs: "gated" (f_rho on the pairs inside the
    gate, L_A over them) or "all" (f_rho on every PO-measurement pair of a class and L_A over them, as the
    paper's sums of eqs. L_A1, L_A2 run over every i, j; relu(f_rho) still enhances the gated pairs only:
    outside the gate beta = 0 and the tracker has no likelihood to update a belief with).
    dims, bev (keywords, from the networks at run time): the features' widths, and whether the data has BEV maps
    (without them shape and heat are left out).
    """

    def __init__(self, features: Sequence[Literal["motion", "box", "shape", "heat", "bp"]] = SIMILARITIES,
                 similarity_hidden: Sequence[int] = (64, 32), weight_hidden: Sequence[int] = (128, 64),
                 affinity_hidden: Sequence[int] = (16, 16), motion_scale: float | Sequence[float] = 1.0,
                 box_scale: float | Sequence[float] = 1.0, pairs: Literal["gated", "all"] = "gated",
                 negative_slope: float = 0.01, *, dims: Mapping[str, int] = DEFAULT_DIMS, bev: BevInputs = BevInputs()):
        super().__init__()
        self.pairs = check_affinity_pairs(pairs)
        used = provided(features, SIMILARITIES, dims, bev, "model.networks.affinity.features")
        self.features = tuple(name for name in used if name != "bp")
        if not self.features:
            raise ConfigError("model.networks.affinity.features: at least one of motion, box, shape, heat (D_w's "
                              "input Omega would be empty); switch the affinity network off instead "
                              "(model.networks.affinity=null)")
        self.similarities = used
        dims = {name: int(dims[name]) for name in self.features}
        # D_m, D_b, D_s, D_h: difference -> scalar similarity R_*.
        self.similarity_nets = nn.ModuleDict(
            {name: mlp(dims[name], similarity_hidden, 1, negative_slope) for name in self.features})
        self.weight_net = mlp(sum(dims.values()), weight_hidden, len(self.similarities), negative_slope)  # D_w
        self.affinity_net = mlp(1, affinity_hidden, 1, negative_slope)  # D_Aff
        self.dims = dims
        self.register_buffer("motion_scale", feature_scale(motion_scale, 4, "motion_scale"), persistent=False)
        self.register_buffer("box_scale", feature_scale(box_scale, 3, "box_scale"), persistent=False)
        # sum of omega over the pairs of the training calls since the last mean_weights(), and their number
        self._weight_sum: torch.Tensor | None = None
        self._weight_pairs = 0

    def differences(self, po: PoFeatures, meas: MeasurementFeatures, pair_index: torch.Tensor
                    ) -> dict[str, torch.Tensor]:
        """L_m, L_b, L_s, L_h for the pairs, each [K, d], in the network's dtype."""
        i, j = pair_index[:, 0], pair_index[:, 1]
        dtype = self.weight_net[0].weight.dtype
        scales = dict(motion=self.motion_scale, box=self.box_scale)
        out = {}
        for name in self.features:
            po_value, meas_value = getattr(po, name), getattr(meas, name)
            for who, value in (("PoFeatures", po_value), ("MeasurementFeatures", meas_value)):
                if value is None:
                    raise ValueError(f"AffinityNetwork uses the {name} feature, but {who}.{name} is None")
                if value.shape[1] != self.dims[name]:
                    raise ValueError(f"{who}.{name} has {value.shape[1]} columns, AffinityNetwork expects "
                                     f"{self.dims[name]}")
            diff = po_value[i] - meas_value[j]
            if name in scales:
                diff = diff / scales[name].to(diff.dtype)
            out[name] = diff.to(dtype)
        return out

    def forward(self, po: PoFeatures, meas: MeasurementFeatures, beta_hat_pairs: torch.Tensor,
                pair_index: torch.Tensor) -> torch.Tensor:
        """Affinity coefficients f_rho [K] of the K pairs.

        pair_index: [K, 2] long, rows (i, j) with 0-based PO index i < I and 0-based measurement index
        j < J (measurement j is column j + 1 of beta). beta_hat_pairs: [K], the normalised message
        beta_hat^{ij} of each pair (R_BP); ignored when use_bp is off.
        """
        if pair_index.dim() != 2 or pair_index.shape[1] != 2 or pair_index.dtype != torch.long:
            raise ValueError(f"pair_index must be a long tensor [K, 2], got {pair_index.dtype} "
                             f"{list(pair_index.shape)}")
        k = pair_index.shape[0]
        if beta_hat_pairs.shape != (k,):
            raise ValueError(f"beta_hat_pairs must have shape [{k}] (one per pair), got {list(beta_hat_pairs.shape)}")
        if k and (int(pair_index[:, 0].min()) < 0 or int(pair_index[:, 0].max()) >= len(po)
                  or int(pair_index[:, 1].min()) < 0 or int(pair_index[:, 1].max()) >= len(meas)):
            raise ValueError(f"pair_index out of range for I = {len(po)} POs and J = {len(meas)} measurements")
        diffs = self.differences(po, meas, pair_index)
        terms = [self.similarity_nets[name](diffs[name]) for name in self.features]  # R_m, R_b, R_s, R_h
        if "bp" in self.similarities:
            terms.append(beta_hat_pairs.to(terms[0].dtype).unsqueeze(1))  # R_BP
        r_vector = torch.cat(terms, dim=1)  # [K, n]
        omega = torch.sigmoid(self.weight_net(torch.cat([diffs[name] for name in self.features], dim=1)))
        r_overall = (omega * r_vector).sum(dim=1, keepdim=True)  # R = omega^T R
        if k and self.training:
            total = omega.detach().sum(dim=0)
            self._weight_sum = total if self._weight_sum is None else self._weight_sum + total
            self._weight_pairs += k
        return self.affinity_net(r_overall).squeeze(1)

    def mean_weights(self) -> dict[str, float]:
        """The mean fusion weight omega per similarity over every pair of the training-mode calls since the
        last read (a training step: all classes and frames of its window), then reset; {} without pairs."""
        if not self._weight_pairs:
            return {}
        mean = self._weight_sum / self._weight_pairs
        self._weight_sum, self._weight_pairs = None, 0
        return {name: float(w) for name, w in zip(self.similarities, mean)}
