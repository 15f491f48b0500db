"""NEBP as published: Liang and Meyer's graph neural network exchanging messages with BP (Table II, second row).

M. Liang and F. Meyer, "Neural Enhanced Belief Propagation for Multiobject Tracking", IEEE TSP 2024 (arXiv
2212.08340), and the authors' public implementation (its data-association routine `loopy_bp_da`, its loss
`mot_loss` and the training script around them; read to understand the method, not copied). Per class and
frame, on the data-association part of the factor graph (one node per legacy PO i, one per measurement j,
one edge per scored PO-measurement pair):

1. Node embeddings from the features of eqs. (D1)/(D2): h^(0) = [G_m(motion), G_s(shape), E(class)], the
   motion feature being the MMSE estimate of PO i or the measurement z_j (x, y, vx, vy), the shape feature the
   BEV encoder's output at the PO's previous estimate or at z_j, E a learned embedding of the tracking class
   (class conditioning: one network serves every class and every GNN function sees which). G_m and G_s are
   shared by POs and measurements: both live in the same spaces.
2. BP first: L_bp iterations of the data-association messages (`pair_messages`: mu_ij PO -> measurement,
   nu_ij measurement -> PO) on the row-normalised beta_hat and xi.
3. GNN message passing on the messages BP exchanges, S passes:
       e_ij <- G_e(e_ij, h_i, h_j, mu_ij / (1 + mu_ij), nu_ij, beta_i(j)),   e_ij = 0 at first,
       h_i  <- G_po(h_i, sum_j e_ij, beta_i(0)),
       h_j  <- G_meas(h_j, sum_i e_ij, (xi_j - 1) / xi_j),
   then the learned additive correction of every PO's association row, a = 0 included:
       f_rho^{ij} = G_rho(e_ij, h_i, h_j),   f_rho^{i0} = G_0(h_i, beta_i(0)).
4. Enhancement (the reference's rule):
       beta_i(0) <- beta_i(0) + relu(f_rho^{i0}),
       beta_i(j) <- f_omega^j beta_i(j) + relu(f_rho^{ij})   (gated pairs; f_omega^j beta_i(j) elsewhere),
       xi_j      <- 1 + f_omega^j (xi_j - 1),
   and BP runs again on the enhanced messages (warm-started from its last nu). Steps 3-4 repeat
   `gnn_exchanges` times; after the last the tracker's own data association (and its belief update) runs on
   the enhanced messages, so BP iterations and GNN passes alternate on the same messages throughout.
5. The false-alarm network, on the measurement side and outside the GNN:
       f_omega^j = sigmoid(D_F(shape_j, score_j, E(class_j))),
   the probability that measurement j is object-originated. It scales the new-PO message xi_j and the
   legacy messages beta_i(j) of that measurement (step 4). At inference (eval mode) it is sharpened around a
   threshold t: with `false_alarm_sharpness` null it is thresholded (f_omega = 1 if f_omega >= t else 0), with
   a number s it is sigmoid(s (logit - logit(t))); training uses the raw f_omega.

Losses (NEBP+ Table II: "NEBP that makes use of the loss functions L_A1-L_A3", i.e. L_A and L_F of NEBP+):
L_A on sigmoid(f_rho^{ij}) of the scored pairs, L_F on f_omega against true detection / false alarm. The
correction of beta_i(0) has no term in them; it is trained, with the whole row, as the reference trains its
corrections: L_R (`nn/losses.py:association_loss`), the cross-entropy of the association marginals BP gives
after the enhancement, -log p(a_i = j) for the true pair and 0.01 (-log p(a_i = 0)) for a PO without a true
measurement (`lit/objective.py:frame_losses`). A supervised target for sigmoid(f_rho^{i0}) alone would
not do: relu(f_rho^{i0}) of a PO that is probably missed outweighs every beta_hat(j) <= 1 of its row, and such a
correction unlearns the association of most POs.

Where the papers leave a choice open, as the authors' code does:
- the correction enters through a relu and is added to the row-normalised beta_hat; f_omega multiplies the
  legacy columns (not a = 0) and xi - 1; the reference's outer relu is a no-op on these non-negative sums;
- f_omega comes from its own network on the measurement's appearance and detection score, not from the GNN;
- BP first, then S = 3 GNN passes on the same BP messages per exchange, then the enhancement and BP again
  (`gnn_passes`, `gnn_exchanges`; with several exchanges the enhancement compounds, as in the reference);
- the corrections of a pair outside the gate are not applied (the reference prunes corrections by a distance
  mask; here the tracker's gate is that mask: outside it beta = 0 and no belief could be updated);
- sharpening at inference only, by a threshold or a scaled sigmoid (the reference's per-class choice); the
  reference also drops, while training, the new POs of measurements with f_omega < 0.5, which the thresholded
  f_omega does at inference (xi = 1: no new-object evidence) and training here leaves to the raw f_omega.
Where the reference is not available in the form published here (its GNN module), the simplest choice
consistent with the papers: every G_* an MLP with leaky ReLU hidden layers, shared over the passes; sums over
the neighbours; BP's quantities enter bounded, in [0, 1] (mu_ij reaches 1 / beta_hat_i(0), 10^5 and more for
a PO that exists for sure, and would saturate every function it enters: mu / (1 + mu) is measurement j's share
of PO i's options; nu_ij, the normalised beta and (xi - 1) / xi, the new-object share of xi, are in [0, 1]
already); positions centred on the mean position of the class's nodes (the translation of the scene carries no
information) and divided by motion_scale; the class embedding concatenated to h^(0) and to D_F's
input. NEBP+'s additions (the box and heat features) are off by default and switchable (`Gnn.features`,
`NebpFalseAlarm.inputs`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Callable, Literal, Sequence

import torch
from torch import nn

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import (EnhancementNetworks, Enhanced, build_encoder, check_affinity_pairs, check_messages,
                                    feature_dims, last_linear, provided, scored_pairs)
from nebp_lightning.nn.encoder import BevEncoder, BevInputs
from nebp_lightning.nn.enhancement import enhance_messages, normalise_beta
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, feature_scale
from nebp_lightning.nn.mlp import mlp

BP_EDGE_INPUTS = 3  # mu_ij, nu_ij, beta_i(j)
_TINY = torch.finfo(torch.float64).tiny


def sum_over(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """Sums of values [K, ...] by index [K] into [size, ...]."""
    return values.new_zeros(size, *values.shape[1:]).index_add(0, index, values)


def pair_messages(b0: torch.Tensor, b_pairs: torch.Tensor, pair_index: torch.Tensor, xi: torch.Tensor,
                  iterations: int, nu: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu [K], nu [K]) after `iterations` data-association iterations on the K pairs (scalar form of the
    paper's varphi/epsilon messages, bp/association.py):
        mu_ij = beta_i(j) / (beta_i(0) + sum_{j' != j} beta_i(j') nu_ij'),   nu_ij = 1 / (xi_j + sum_{i' != i} mu_i'j).
    b0 [I] = beta_i(0), b_pairs [K] = beta_i(j) at pair_index [K, 2] (PO i, measurement j), xi [J]; nu: the
    messages to start from (None: nu = 1, i.e. BP's neutral start). Differentiable."""
    i, j = pair_index[:, 0], pair_index[:, 1]
    num_po, num_meas = b0.shape[0], xi.shape[0]
    nu = torch.ones_like(b_pairs) if nu is None else nu
    mu = b_pairs
    for _ in range(iterations):
        weighted = b_pairs * nu
        mu = b_pairs / (torch.index_select(b0 + sum_over(weighted, i, num_po), 0, i) - weighted).clamp_min(_TINY)
        nu = 1.0 / (torch.index_select(xi + sum_over(mu, j, num_meas), 0, j) - mu)
    return mu, nu


def pair_marginals(b0: torch.Tensor, b_pairs: torch.Tensor, pair_index: torch.Tensor, nu: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(p(a_i = 0) [I], p(a_i = j) [K]) from the messages: p(a_i = j) is proportional to beta_i(j) nu_ij."""
    weighted = b_pairs * nu
    total = (b0 + sum_over(weighted, pair_index[:, 0], b0.shape[0])).clamp_min(_TINY)
    return b0 / total, weighted / torch.index_select(total, 0, pair_index[:, 0])


def centred_motion(motion: torch.Tensor, groups: torch.Tensor, num_groups: int) -> torch.Tensor:
    """motion [N, 4] with the positions minus the mean position of its group (groups [N] in 0..num_groups-1)."""
    if not len(motion):
        return motion
    count = sum_over(torch.ones_like(motion[:, 0]), groups, num_groups).clamp_min(1.0)
    centre = sum_over(motion[:, :2], groups, num_groups) / count[:, None]
    return motion - torch.cat([torch.index_select(centre, 0, groups), motion.new_zeros(len(motion), 2)], 1)


NODE_FEATURES = ("motion", "box", "shape", "heat", "bp", "class")  # Gnn.features in order
FALSE_ALARM_INPUTS = ("box", "shape", "heat", "score", "class")  # NebpFalseAlarm.inputs in order
APPEARANCE = ("box", "shape", "heat")


@dataclass(frozen=True)
class Gnn:
    """NEBP's GNN and its corrections f_rho of every PO's association row, a = 0 included (module doc, steps 1-4).

    features: the node features, motion and shape (NEBP's), box and heat (NEBP+'s, not NEBP's) and class (the
    class embedding E in every node state), and bp (BP's messages into the GNN). node_dim: the width of each
    node-feature branch, edge_dim of the edge embeddings e, hidden: the hidden layers of every G_*; passes S,
    exchanges the BP -> GNN -> enhanced BP rounds per frame, bp_iterations L_bp per BP run. pairs: the GNN's
    edges and the pairs of L_A, "gated" or "all" (every pair of a class). motion_scale: node positions (centred
    on the class's mean) and velocities are divided by it."""

    features: Sequence[Literal["motion", "box", "shape", "heat", "bp", "class"]] = ("motion", "shape", "bp", "class")
    node_dim: int = 32
    edge_dim: int = 32
    hidden: Sequence[int] = (64,)
    passes: int = 3
    exchanges: int = 1
    bp_iterations: int = 10
    pairs: Literal["gated", "all"] = "gated"
    motion_scale: float | Sequence[float] = (10.0, 10.0, 2.0, 2.0)

    def __post_init__(self) -> None:
        check_affinity_pairs(self.pairs, "model.networks.gnn.pairs")
        for key in ("passes", "exchanges", "bp_iterations", "node_dim", "edge_dim"):
            value = getattr(self, key)
            if int(value) != value or value < 1:
                raise ConfigError(f"model.networks.gnn.{key} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class NebpFalseAlarm:
    """NEBP's false-alarm network D_F (module doc, step 5): inputs of the measurement's box, shape, heat, detection
    score and class (its embedding E), hidden layers; at inference f_omega is thresholded at threshold t, or with
    a sharpness s, sigmoid(s (logit - logit(t))) (sharpness null: thresholding)."""

    inputs: Sequence[Literal["box", "shape", "heat", "score", "class"]] = ("shape", "score", "class")
    hidden: Sequence[int] = (64, 32)
    threshold: float = 0.5
    sharpness: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < float(self.threshold) < 1.0:
            raise ConfigError(f"model.networks.false_alarm.threshold must lie in (0, 1), got {self.threshold!r}")
        if self.sharpness is not None and not float(self.sharpness) > 0:
            raise ConfigError(f"model.networks.false_alarm.sharpness must be positive or null (thresholding), got "
                              f"{self.sharpness!r}")


class NebpNetworks(EnhancementNetworks):
    """NEBP (module doc) behind the interface of `NebpPlusNetworks`: forward(beta, xi, po, meas, pair_mask) ->
    Enhanced(beta_enh, xi_enh, f_rho, f_omega, f_omega_logit, f_rho_missed).

    encoder: the factory of the BEV encoder (`BevEncoder`; NEBP's reads the shape map only), None: no BEV
    features. gnn (`Gnn`): the GNN and its corrections f_rho, None: off. false_alarm (`NebpFalseAlarm`): D_F and
    f_omega, None: off. class_dim: the width of the class embedding E (0: no class conditioning). Boxes are
    divided by box_scale. bev, u (keywords, at run time): the data's BEV inputs (without BEV maps shape and heat
    are switched off with a warning) and the weight of L_F2 (which NEBP's f_omega does not read).
    """

    all_classes_at_once = True  # the GNN's edges pair one class; centring and BP run per class; E gives the class

    def __init__(self, encoder: Callable[..., BevEncoder] | None = partial(BevEncoder, maps=("shape",)),
                 gnn: Gnn | None = Gnn(), false_alarm: NebpFalseAlarm | None = NebpFalseAlarm(), class_dim: int = 8,
                 box_scale: float | Sequence[float] = 1.0, negative_slope: float = 0.01, *,
                 bev: BevInputs = BevInputs(), u: float = 0.5):
        super().__init__()
        self.use_affinity, self.use_false_alarm = gnn is not None, false_alarm is not None
        if int(class_dim) != class_dim or class_dim < 0:
            raise ConfigError(f"model.networks.class_dim must be a non-negative integer, got {class_dim!r}")
        self.encoder = build_encoder(encoder, bev, self.use_affinity or self.use_false_alarm, "NEBP")
        dims = feature_dims(self.encoder)
        node = provided(gnn.features, NODE_FEATURES, dims, bev, "model.networks.gnn.features") if gnn else ()
        inputs = (provided(false_alarm.inputs, FALSE_ALARM_INPUTS, dims, bev, "model.networks.false_alarm.inputs")
                  if false_alarm else ())
        self.appearance = tuple(name for name in node if name in APPEARANCE)  # of the nodes (G_s)
        self.false_alarm_appearance = tuple(name for name in inputs if name in APPEARANCE)  # of D_F
        self.node_class = "class" in node and class_dim > 0
        self.false_alarm_class = "class" in inputs and class_dim > 0
        self.use_motion, self.use_bp, self.use_score = "motion" in node, "bp" in node, "score" in inputs
        if self.use_affinity and not (self.use_motion or self.appearance):
            raise ConfigError("model.networks.gnn.features: at least one of motion, box, shape, heat (the node "
                              "embeddings would be empty)")
        if self.use_false_alarm and not (self.false_alarm_appearance or self.use_score or self.false_alarm_class):
            raise ConfigError(f"model.networks.false_alarm.inputs: at least one of {list(FALSE_ALARM_INPUTS)}")
        self.affinity_pairs = gnn.pairs if gnn else "gated"
        self.gnn_passes, self.gnn_exchanges, self.bp_iterations = ((int(gnn.passes), int(gnn.exchanges),
                                                                     int(gnn.bp_iterations)) if gnn else (0, 0, 0))
        self.false_alarm_threshold = float(false_alarm.threshold) if false_alarm else 0.5
        self.false_alarm_sharpness = None if not false_alarm or false_alarm.sharpness is None \
            else float(false_alarm.sharpness)
        self.edge_dim = int(gnn.edge_dim) if gnn else 0
        hidden = tuple(gnn.hidden) if gnn else ()
        self.class_embedding = (nn.Embedding(len(TRACKING_CLASSES), int(class_dim))
                                if self.node_class or self.false_alarm_class else None)
        self.motion_net = self.appearance_net = None
        self.node_dim = int(class_dim) if self.node_class else 0
        if gnn:
            node_dim = int(gnn.node_dim)
            if self.use_motion:
                self.motion_net = mlp(4, hidden, node_dim, negative_slope)  # G_m
            if self.appearance:
                self.appearance_net = mlp(sum(dims[name] for name in self.appearance), hidden, node_dim,
                                          negative_slope)  # G_s
            self.node_dim += node_dim * ((self.motion_net is not None) + (self.appearance_net is not None))
            h, e, bp = self.node_dim, self.edge_dim, self.use_bp
            self.edge_net = mlp(e + 2 * h + BP_EDGE_INPUTS * bp, hidden, e, negative_slope)  # G_e
            self.po_net = mlp(h + e + bp, hidden, h, negative_slope)  # G_po
            self.meas_net = mlp(h + e + bp, hidden, h, negative_slope)  # G_meas
            self.affinity_head = mlp(e + 2 * h, hidden, 1, negative_slope)  # G_rho
            self.missed_head = mlp(h + bp, hidden, 1, negative_slope)  # G_0
        width = (sum(dims[name] for name in self.false_alarm_appearance) + self.use_score
                 + int(class_dim) * self.false_alarm_class)
        self.false_alarm_net = (mlp(width, tuple(false_alarm.hidden), 1, negative_slope)
                                if false_alarm else None)  # D_F
        self.register_buffer("motion_scale", feature_scale(gnn.motion_scale if gnn else 1.0, 4, "motion_scale"),
                             persistent=False)
        self.register_buffer("box_scale", feature_scale(box_scale, 3, "box_scale"), persistent=False)

    # --- features -----------------------------------------------------------------------------------
    @property
    def _dtype(self) -> torch.dtype:
        parameter = next(iter(self.parameters()), None)
        return parameter.dtype if parameter is not None else torch.float32

    def _appearance(self, features: PoFeatures | MeasurementFeatures, names: tuple[str, ...]) -> torch.Tensor:
        parts = []
        for name in names:
            value = getattr(features, name)
            if value is None:
                raise ValueError(f"NEBP uses the {name} feature, but {type(features).__name__}.{name} is None")
            parts.append(value / self.box_scale.to(value.dtype) if name == "box" else value)
        return torch.cat([p.to(self._dtype) for p in parts], dim=1)

    @staticmethod
    def _classes(features: PoFeatures | MeasurementFeatures, other: MeasurementFeatures | None = None) -> torch.Tensor:
        """The class index of every PO or measurement; POs without one take the single class of the measurements
        `other` (a per-class step labels only its measurements)."""
        if features.class_index is not None:
            return features.class_index.long()
        if other is not None and other.class_index is not None and len(other.class_index.unique()) <= 1:
            fill = int(other.class_index[0]) if len(other.class_index) else 0
            return torch.full((len(features),), fill, dtype=torch.long, device=other.class_index.device)
        raise ValueError(f"NEBP conditions on the class (features: class), but {type(features).__name__}.class_index "
                         "is None")

    def node_embeddings(self, po: PoFeatures, meas: MeasurementFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        """h^(0) of the POs [I, node_dim] and of the measurements [J, node_dim] (module doc, step 1)."""
        parts_po: list[torch.Tensor] = []
        parts_meas: list[torch.Tensor] = []
        if self.motion_net is not None:
            motion = torch.cat([po.motion, meas.motion.to(po.motion.dtype)])
            groups = self._groups(po, meas)
            centred = centred_motion(motion, groups, int(groups.max()) + 1 if len(groups) else 1)
            embedded = self.motion_net((centred / self.motion_scale.to(centred.dtype)).to(self._dtype))
            parts_po.append(embedded[:len(po)])
            parts_meas.append(embedded[len(po):])
        if self.appearance_net is not None:
            parts_po.append(self.appearance_net(self._appearance(po, self.appearance)))
            parts_meas.append(self.appearance_net(self._appearance(meas, self.appearance)))
        if self.node_class:
            parts_po.append(self.class_embedding(self._classes(po, meas)))
            parts_meas.append(self.class_embedding(self._classes(meas)))
        return torch.cat(parts_po, dim=1), torch.cat(parts_meas, dim=1)

    @staticmethod
    def _groups(po: PoFeatures, meas: MeasurementFeatures) -> torch.Tensor:
        """The centring group of every PO and measurement: its class when both sides carry one, else one group."""
        if po.class_index is None or meas.class_index is None:
            return torch.zeros(len(po) + len(meas), dtype=torch.long, device=po.motion.device)
        return torch.cat([po.class_index, meas.class_index]).long()

    # --- the false-alarm network ----------------------------------------------------------------------
    def false_alarm_logit(self, meas: MeasurementFeatures) -> torch.Tensor:
        """D_F's pre-sigmoid output [J] (module doc, step 5)."""
        parts = [self._appearance(meas, self.false_alarm_appearance)] if self.false_alarm_appearance else []
        if self.use_score:
            if meas.score is None:
                raise ValueError("NEBP uses the detection score (inputs: score), but MeasurementFeatures.score is None")
            parts.append(meas.score.to(self._dtype).unsqueeze(1))
        if self.false_alarm_class:
            parts.append(self.class_embedding(self._classes(meas)))
        return self.false_alarm_net(torch.cat(parts, dim=1)).squeeze(1)

    def sharpened(self, logit: torch.Tensor) -> torch.Tensor:
        """f_omega from D_F's logit: sigmoid(logit) in training; at inference thresholded at t, or
        sigmoid(s (logit - logit(t))) with a sharpness s."""
        if self.training:
            return torch.sigmoid(logit)
        shift = math.log(self.false_alarm_threshold / (1.0 - self.false_alarm_threshold))
        if self.false_alarm_sharpness is None:
            return (logit >= shift).to(logit.dtype)
        return torch.sigmoid(self.false_alarm_sharpness * (logit - shift))

    # --- GNN and BP -----------------------------------------------------------------------------------
    def gnn_pass(self, h_po, h_meas, edge, pair_index, bp_edge, bp_po, bp_meas):
        """One GNN pass (module doc, step 3): the edge update, then both node updates."""
        i, j = pair_index[:, 0], pair_index[:, 1]
        extra = lambda t: [] if t is None else [t]  # noqa: E731
        edge = self.edge_net(torch.cat([edge, torch.index_select(h_po, 0, i), torch.index_select(h_meas, 0, j),
                                        *extra(bp_edge)], dim=1))
        h_po = self.po_net(torch.cat([h_po, sum_over(edge, i, len(h_po)), *extra(bp_po)], dim=1))
        h_meas = self.meas_net(torch.cat([h_meas, sum_over(edge, j, len(h_meas)), *extra(bp_meas)], dim=1))
        return h_po, h_meas, edge

    def forward(self, beta: torch.Tensor, xi: torch.Tensor, po: PoFeatures, meas: MeasurementFeatures,
                pair_mask: torch.Tensor | None = None) -> Enhanced:
        """Corrections, f_omega and the enhanced messages of one class and frame (or of the stacked classes of a
        frame), module doc steps 1-5.

        beta [I, J+1], xi [J] from the tracker; pair_mask [I, J] bool, the gated pairs (default: beta > 0).
        beta_enh is returned row-normalised up to the corrections (the data association ignores row scales).
        """
        pair_mask = check_messages(beta, po, meas, pair_mask)
        num_po, num_meas = beta.shape[0], beta.shape[1] - 1
        f_omega, logit = beta.new_ones(num_meas), None
        if self.false_alarm_net is not None:
            logit = self.false_alarm_logit(meas)
            f_omega = self.sharpened(logit).to(beta.dtype)
        f_rho = beta.new_zeros(num_po, num_meas)
        if not self.use_affinity:
            beta_enh, xi_enh = enhance_messages(beta, xi, f_rho, f_omega, pair_mask)
            return Enhanced(beta_enh, xi_enh, f_rho, f_omega, logit)
        beta_hat = normalise_beta(beta)
        pair_index = scored_pairs(self.affinity_pairs, pair_mask, po.class_index, meas.class_index).nonzero()
        i, j = pair_index[:, 0], pair_index[:, 1]
        gated = pair_mask[i, j].to(beta.dtype)
        b0, b_pairs, x = beta_hat[:, 0], beta_hat[:, 1:][i, j], xi.to(beta.dtype)
        f_omega_pairs = torch.index_select(f_omega, 0, j)
        h_po, h_meas = self.node_embeddings(po, meas)
        edge = h_po.new_zeros(len(pair_index), self.edge_dim)
        mu, nu = pair_messages(b0, b_pairs, pair_index, x, self.bp_iterations)
        for exchange in range(self.gnn_exchanges):
            bp = [None, None, None]
            if self.use_bp:
                bp = [torch.stack([mu / (1.0 + mu), nu, b_pairs], 1).to(self._dtype),
                      b0.unsqueeze(1).to(self._dtype), ((x - 1.0) / x).unsqueeze(1).to(self._dtype)]
            for _ in range(self.gnn_passes):
                h_po, h_meas, edge = self.gnn_pass(h_po, h_meas, edge, pair_index, *bp)
            pair_correction = self.affinity_head(torch.cat([edge, torch.index_select(h_po, 0, i),
                                                            torch.index_select(h_meas, 0, j)], dim=1))
            missed_correction = self.missed_head(torch.cat([h_po, *([bp[1]] if self.use_bp else [])], dim=1))
            pair_correction = pair_correction.squeeze(1).to(beta.dtype)
            missed_correction = missed_correction.squeeze(1).to(beta.dtype)
            b0 = b0 + torch.relu(missed_correction)
            b_pairs = f_omega_pairs * b_pairs + torch.relu(pair_correction) * gated
            x = x + (f_omega - 1.0) * (x - 1.0)
            if exchange + 1 < self.gnn_exchanges:  # after the last exchange the tracker's data association runs
                mu, nu = pair_messages(b0, b_pairs, pair_index, x, self.bp_iterations, nu)
        legacy = (f_omega * beta_hat[:, 1:]).index_put((i, j), b_pairs)
        beta_enh = torch.cat([b0.unsqueeze(1), legacy], dim=1)
        f_rho = f_rho.index_put((i, j), pair_correction)
        return Enhanced(beta_enh, x, f_rho, f_omega, logit, missed_correction)

    def output_layers(self) -> tuple[nn.Linear | None, nn.Linear | None]:
        return (last_linear(self.affinity_head) if self.use_affinity else None,
                last_linear(self.false_alarm_net) if self.false_alarm_net is not None else None)

    def init_near_bp(self, affinity_bias: float, false_alarm_bias: float) -> None:
        """As EnhancementNetworks.init_near_bp; the correction of beta_i(0) starts at affinity_bias too."""
        super().init_near_bp(affinity_bias, false_alarm_bias)
        if self.use_affinity:
            nn.init.constant_(last_linear(self.missed_head).bias, affinity_bias)
