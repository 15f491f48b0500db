"""NEBP: the graph neural network of Liang and Meyer exchanging messages with BP (Table II, second row).

M. Liang and F. Meyer, "Neural Enhanced Belief Propagation for Multiobject Tracking", IEEE TSP 2024
(arXiv 2212.08340; FUSION-22 version arXiv 2203.09948). The GNN runs on the data-association part
of the factor graph: one node per legacy PO i (variable (y_i, a_i)), one node per measurement j (variable
(y_j, b_j), the new PO it may start), and one edge per PO-measurement pair (i, j) whose factor phi^{ij} is
there, i.e. the pairs inside the gate (`pair_mask`). Per class and frame:

1. Node embeddings of POs and measurements from their features. Every node gets
       h^(0) = G_motion(motion) + G_appearance(box, shape, heat),
   the motion feature being the MMSE estimate of PO i (x, y, vx, vy) or the measurement z_j, and the
   appearance the box and the BEV shape/heat features of eqs. (D1)/(D2) (the encoder is the one NEBP+
   uses). G_motion and G_appearance are shared by POs and measurements: both live in the same spaces.
2. BP messages into the GNN. BP is run first on the
   model's messages (`association_marginals` on beta, xi); what it computed enters as
       edge (i, j):        beta_hat^{ij} and the association probability p(a_i = j),
       PO node i:          beta_hat^{i0} and p(a_i = 0),
       measurement node j: log xi_j and p(b_j = 0).
3. Iterative GNN message passing, l = 1..L, an edge update then a node update:
       e^(l)_ij = G_e(e^(l-1)_ij, h^(l-1)_i, h^(l-1)_j, BP_ij),           e^(0) = 0,
       h^(l)_i  = G_po(h^(l-1)_i, sum_{j in N(i)} e^(l)_ij, BP_i),
       h^(l)_j  = G_meas(h^(l-1)_j, sum_{i in N(j)} e^(l)_ij, BP_j).
4. Outputs that enhance BP, the legacy messages (association) and the new POs (false-alarm rejection):
       f_rho^{ij}   = G_rho(e^(L)_ij, h^(L)_i, h^(L)_j)          (affinity, per gated pair),
       f_omega^j    = sigmoid(G_omega(h^(L)_j [, score_j]))       (false-alarm rejection, per measurement),
   and BP re-runs with NEBP's enhancement rule, which NEBP+ (Sec. III-C, "as in [NEBP]") restates and
   `enhance_messages` implements: beta_enh_i(j) = f_omega^j beta_hat_i(j) + relu(f_rho^{ij}) on gated
   pairs, beta_enh_i(0) = beta_hat_i(0), xi_enh = 1 + f_omega (xi - 1).

Trained with NEBP+'s L_A (on f_rho over the gated pairs) and L_F (on f_omega), Table II: "NEBP that makes
use of the loss functions L_A1-L_A3". The difference to NEBP+ is the architecture: node embeddings of the
raw features, pair information learned from the concatenated embeddings and the graph context, where NEBP+
feeds precomputed feature differences of each pair and fuses the similarities with learned weights.

Sources. NEBP+ (Sec. I, III-C, IV) says what NEBP is: a GNN exchanging messages with BP, enhancing the
normalised BP messages by the rule above, without NEBP+'s precomputed pair differences and fusion weights.
The NEBP paper's body could not be consulted here (only its abstract); the structure above also follows the
authors' public NEBP reference implementation (read, not copied): node features = [motion, appearance],
the GNN fed with BP's data-association messages, the normalised beta and xi, a few (3) GNN iterations, its
pair output added through a relu to f_omega-scaled beta_hat on gated pairs only. Two deliberate
differences to that implementation: BP's messages enter as the association probabilities they give
(p(a_i = j), p(b_j = 0); functions of the phi/epsilon messages of Sec. III-A) rather than the raw
messages; and f_omega is read out of the measurement node after the GNN, where the reference computes it
with an MLP on the measurement's own appearance (and score) - the same input as h^(0)_j here, to which the
GNN adds the measurement's neighbourhood (on the embedded data a phantom detection is told from a true one
mainly by comparison with the POs near it).

Where the papers are silent, the simplest choice consistent with them:
- one BP -> GNN -> BP exchange per frame (the tracker's enhancement hook), the GNN's L iterations inside
  it (the reference can repeat the exchange);
- the functions G_* are MLPs with leaky ReLU hidden layers (as every network of NEBP+), shared over the L
  iterations; aggregation is a sum over the gated neighbours; e^(0) = 0;
- positions enter centred on the mean position of all nodes of the class and frame (the translation of
  the scene carries no information; the mean is the same under any order of POs and measurements), then
  divided by motion_scale; boxes divided by box_scale;
- use_score (off by default, as for NEBP+) appends the detection score to G_omega's input;
- f_rho's readout also sees the two end nodes, so that every node update takes part in the output.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import EnhancementNetworks, Enhanced, bev_switches, check_messages, last_linear
from nebp_lightning.nn.enhancement import enhance_messages, normalise_beta
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, feature_scale
from nebp_lightning.nn.mlp import mlp

BP_EDGE_INPUTS = 2  # beta_hat^{ij}, p(a_i = j)
BP_NODE_INPUTS = 2  # PO: beta_hat^{i0}, p(a_i = 0); measurement: log xi_j, p(b_j = 0)


def centred_motion(po_motion: torch.Tensor, meas_motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions minus the mean position of all POs and measurements; velocities as they are."""
    xy = torch.cat([po_motion[:, :2], meas_motion[:, :2]])
    if not len(xy):
        return po_motion, meas_motion
    centre = torch.cat([xy.mean(0), xy.new_zeros(2)])
    return po_motion - centre, meas_motion - centre


def bp_inputs(beta: torch.Tensor, xi: torch.Tensor, pair_mask: torch.Tensor, iterations: int
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What BP says about the graph: edge inputs [K, 2] (gated pairs in pair_mask.nonzero() order), PO node
    inputs [I, 2] and measurement node inputs [J, 2] (see the module doc)."""
    beta_hat = normalise_beta(beta)
    p_legacy, p_new = association_marginals(beta, xi, iterations)
    edge = torch.stack([beta_hat[:, 1:][pair_mask], p_legacy[:, 1:][pair_mask]], dim=1)
    po = torch.stack([beta_hat[:, 0], p_legacy[:, 0]], dim=1)
    meas = torch.stack([torch.log(xi.clamp_min(1.0)), p_new], dim=1)
    return edge, po, meas


def sum_over(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """Sum of the rows of values [K, D] by index [K] into [size, D]."""
    return values.new_zeros(size, values.shape[1]).index_add(0, index, values)


class NebpNetworks(EnhancementNetworks):
    """The NEBP GNN (module doc) behind the interface of `NebpPlusNetworks`: forward(beta, xi, po, meas,
    pair_mask) -> Enhanced(beta_enh, xi_enh, f_rho, f_omega, f_omega_logit).

    use_affinity / use_false_alarm switch the two outputs (both on in NEBP); use_motion, use_box, use_shape,
    use_heat select the node features; use_bp feeds BP's messages into the GNN. node_dim and edge_dim are the
    widths of h and e, gnn_hidden the hidden layers of every G_*, gnn_iterations L, bp_iterations the
    iterations of the BP run whose messages enter the GNN. The remaining keys are those of NebpPlusNetworks.
    """

    def __init__(self, use_affinity: bool = True, use_false_alarm: bool = True, use_motion: bool = True,
                 use_box: bool = True, use_shape: bool = True, use_heat: bool = True, use_bp: bool = True,
                 use_score: bool = False, bev_available: bool = True, shape_channels: int = 64,
                 heat_channels: int = 32, patch_size: int = 8, shape_dim: int = 64, heat_dim: int = 32,
                 encoder_conv_channels: Sequence[int] = (32, 32), encoder_hidden: Sequence[int] = (128,),
                 node_dim: int = 64, edge_dim: int = 32, gnn_hidden: Sequence[int] = (64,), gnn_iterations: int = 3,
                 bp_iterations: int = 10, motion_scale: float | Sequence[float] = 1.0,
                 box_scale: float | Sequence[float] = 1.0, negative_slope: float = 0.01,
                 encoder_statistics: bool = False, heat_class_aligned: bool = False):
        super().__init__()
        use_shape, use_heat = bev_switches(bev_available, use_shape, use_heat, "NEBP")
        self.use_affinity, self.use_false_alarm = bool(use_affinity), bool(use_false_alarm)
        on = self.use_affinity or self.use_false_alarm
        if on and not (use_motion or use_box or use_shape or use_heat):
            raise ConfigError("NEBP: at least one of model.networks.use_motion, use_box, use_shape, use_heat must "
                              "be on (the node embeddings would be empty)")
        for key, value in (("gnn_iterations", gnn_iterations), ("bp_iterations", bp_iterations)):
            if int(value) != value or value < 1:
                raise ConfigError(f"model.networks.{key} must be a positive integer, got {value!r}")
        self._build_encoder(use_shape and on, use_heat and on, shape_channels, heat_channels, patch_size, shape_dim,
                            heat_dim, encoder_conv_channels, encoder_hidden, negative_slope, encoder_statistics,
                            heat_class_aligned)
        self.use_motion, self.use_box, self.use_bp = bool(use_motion), bool(use_box), bool(use_bp)
        self.use_score = bool(use_score) and self.use_false_alarm
        self.gnn_iterations, self.bp_iterations = int(gnn_iterations), int(bp_iterations)
        self.node_dim, self.edge_dim = int(node_dim), int(edge_dim)
        appearance_dim = 3 * self.use_box + int(shape_dim) * self.use_shape + int(heat_dim) * self.use_heat
        bp_edge, bp_node = (BP_EDGE_INPUTS, BP_NODE_INPUTS) if self.use_bp else (0, 0)
        hidden = tuple(gnn_hidden)
        self.motion_net = mlp(4, hidden, self.node_dim, negative_slope) if on and self.use_motion else None
        self.appearance_net = mlp(appearance_dim, hidden, self.node_dim, negative_slope) \
            if on and appearance_dim else None
        if on:
            self.edge_net = mlp(self.edge_dim + 2 * self.node_dim + bp_edge, hidden, self.edge_dim, negative_slope)
            self.po_net = mlp(self.node_dim + self.edge_dim + bp_node, hidden, self.node_dim, negative_slope)
            self.meas_net = mlp(self.node_dim + self.edge_dim + bp_node, hidden, self.node_dim, negative_slope)
        self.affinity_head = (mlp(self.edge_dim + 2 * self.node_dim, hidden, 1, negative_slope)
                              if self.use_affinity else None)
        self.false_alarm_head = (mlp(self.node_dim + self.use_score, hidden, 1, negative_slope)
                                 if self.use_false_alarm else None)
        self.register_buffer("motion_scale", feature_scale(motion_scale, 4, "motion_scale"), persistent=False)
        self.register_buffer("box_scale", feature_scale(box_scale, 3, "box_scale"), persistent=False)

    # --- step 1: node embeddings ------------------------------------------------------------------------
    def _appearance(self, features: PoFeatures | MeasurementFeatures) -> torch.Tensor:
        parts = []
        for name, used in (("box", self.use_box), ("shape", self.use_shape), ("heat", self.use_heat)):
            if not used:
                continue
            value = getattr(features, name)
            if value is None:
                raise ValueError(f"NEBP uses the {name} feature, but {type(features).__name__}.{name} is None")
            parts.append(value / self.box_scale.to(value.dtype) if name == "box" else value)
        dtype = self.appearance_net[0].weight.dtype
        return torch.cat([p.to(dtype) for p in parts], dim=1)

    def node_embeddings(self, po: PoFeatures, meas: MeasurementFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        """h^(0) of the POs [I, node_dim] and of the measurements [J, node_dim]."""
        dtype = self.edge_net[0].weight.dtype
        h_po = torch.zeros(len(po), self.node_dim, dtype=dtype, device=self.motion_scale.device)
        h_meas = torch.zeros(len(meas), self.node_dim, dtype=dtype, device=self.motion_scale.device)
        if self.motion_net is not None:
            po_motion, meas_motion = centred_motion(po.motion, meas.motion.to(po.motion.dtype))
            scale = self.motion_scale.to(po_motion.dtype)
            h_po = h_po + self.motion_net((po_motion / scale).to(dtype))
            h_meas = h_meas + self.motion_net((meas_motion / scale).to(dtype))
        if self.appearance_net is not None:
            h_po = h_po + self.appearance_net(self._appearance(po))
            h_meas = h_meas + self.appearance_net(self._appearance(meas))
        return h_po, h_meas

    # --- step 3: GNN message passing ------------------------------------------------------------------
    def message_passing(self, h_po: torch.Tensor, h_meas: torch.Tensor, pair_index: torch.Tensor,
                        bp_edge: torch.Tensor | None, bp_po: torch.Tensor | None, bp_meas: torch.Tensor | None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """L iterations of edge update then node update; (h_po^(L), h_meas^(L), e^(L) [K, edge_dim])."""
        i, j = pair_index[:, 0], pair_index[:, 1]
        extra = lambda t: [] if t is None else [t]  # noqa: E731
        edge = h_po.new_zeros(len(pair_index), self.edge_dim)
        for _ in range(self.gnn_iterations):
            edge = self.edge_net(torch.cat([edge, h_po[i], h_meas[j], *extra(bp_edge)], dim=1))
            h_po = self.po_net(torch.cat([h_po, sum_over(edge, i, len(h_po)), *extra(bp_po)], dim=1))
            h_meas = self.meas_net(torch.cat([h_meas, sum_over(edge, j, len(h_meas)), *extra(bp_meas)], dim=1))
        return h_po, h_meas, edge

    def forward(self, beta: torch.Tensor, xi: torch.Tensor, po: PoFeatures, meas: MeasurementFeatures,
                pair_mask: torch.Tensor | None = None) -> Enhanced:
        """Coefficients and enhanced messages of one class and frame (module doc, steps 1-4).

        beta [I, J+1], xi [J] from the tracker; pair_mask [I, J] bool, the gated pairs (default: beta > 0).
        With both outputs off, beta_enh is the row-normalised beta and xi_enh = xi.
        """
        pair_mask = check_messages(beta, po, meas, pair_mask)
        num_po, num_meas = beta.shape[0], beta.shape[1] - 1
        f_rho, f_omega, logit = beta.new_zeros(num_po, num_meas), beta.new_ones(num_meas), None
        if self.use_affinity or self.use_false_alarm:
            pair_index = pair_mask.nonzero()
            dtype = self.edge_net[0].weight.dtype
            bp = [None, None, None]
            if self.use_bp:
                bp = [t.to(dtype) for t in bp_inputs(beta, xi, pair_mask, self.bp_iterations)]
            h_po, h_meas, edge = self.message_passing(*self.node_embeddings(po, meas), pair_index, *bp)
            if self.affinity_head is not None:
                values = self.affinity_head(torch.cat([edge, h_po[pair_index[:, 0]], h_meas[pair_index[:, 1]]],
                                                      dim=1)).squeeze(1).to(beta.dtype)
                f_rho = f_rho.index_put((pair_index[:, 0], pair_index[:, 1]), values)
            if self.false_alarm_head is not None:
                if self.use_score and meas.score is None:
                    raise ValueError("NEBP uses the detection score (use_score), but MeasurementFeatures.score is None")
                head_in = [h_meas] + ([meas.score.to(dtype).unsqueeze(1)] if self.use_score else [])
                logit = self.false_alarm_head(torch.cat(head_in, dim=1)).squeeze(1)
                f_omega = torch.sigmoid(logit.to(beta.dtype))
        beta_enh, xi_enh = enhance_messages(beta, xi, f_rho, f_omega, pair_mask)
        return Enhanced(beta_enh, xi_enh, f_rho, f_omega, logit)

    def output_layers(self) -> tuple[nn.Linear | None, nn.Linear | None]:
        return (last_linear(self.affinity_head) if self.affinity_head is not None else None,
                last_linear(self.false_alarm_head) if self.false_alarm_head is not None else None)
