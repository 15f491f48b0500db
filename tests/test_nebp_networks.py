"""NEBP as published (Table II row NEBP, nn/nebp.py): shapes, BP's messages inside the networks, the correction of
the a = 0 entry, the score-fed false-alarm network and its sharpening, class conditioning, one call on stacked
classes, configs, and the train -> checkpoint -> eval.py round trip of experiment=nebp."""

import math
from functools import partial

import pytest
import torch
from hydra import compose, initialize_config_dir

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.cli import CONFIG_DIR
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn import (BevEncoder, Gnn, MeasurementFeatures, NebpFalseAlarm, NebpNetworks, PoFeatures,
                               affinity_loss, false_alarm_loss, normalise_beta)
from nebp_lightning.nn.losses import association_loss
from nebp_lightning.nn.base import last_linear
from nebp_lightning.nn.nebp import pair_marginals, pair_messages
from test_nn_networks import D, inputs
from test_train import ROOT, TINY, compose_train

TINY_GNN = dict(node_dim=8, edge_dim=4, hidden=(8,))


def nebp(gnn: dict | None = {}, false_alarm: dict | None = {}, **kwargs):
    """NEBP of tiny layers; gnn / false_alarm: changes of `Gnn` / `NebpFalseAlarm` (None: off)."""
    torch.manual_seed(0)
    return NebpNetworks(encoder=partial(BevEncoder, maps=("shape",), conv_channels=(4, 4), hidden=(16,)),
                        gnn=None if gnn is None else Gnn(**{**TINY_GNN, **gnn}),
                        false_alarm=None if false_alarm is None else NebpFalseAlarm(**{"hidden": (8,), **false_alarm}),
                        **{"class_dim": 3, **kwargs})


def features(nets, data, class_name="car"):
    po = nets.po_features(data["po_motion"], data["po_box"], *data["po_patches"])
    meas = nets.measurement_features(data["det"], *data["meas_patches"], class_name=class_name)
    return po, meas


def run(nets, data, class_name="car", beta=None):
    beta = data["beta"] if beta is None else beta
    return nets(beta, data["xi"], *features(nets, data, class_name), data["beta"][:, 1:] > 0)


def constant_head(head, value):
    """Make an MLP output `value` whatever its input."""
    layer = last_linear(head)
    torch.nn.init.zeros_(layer.weight)
    torch.nn.init.constant_(layer.bias, value)


@pytest.mark.parametrize("num_po,num_meas", [(3, 4), (0, 4), (3, 0), (0, 0), (1, 1)])
def test_outputs_have_the_shapes_of_the_factor_graph(num_po, num_meas):
    nets = nebp()
    data = inputs(num_po, num_meas)
    mask = data["beta"][:, 1:] > 0
    out = run(nets, data)
    assert out.beta_enh.shape == (num_po, num_meas + 1) and out.f_rho.shape == (num_po, num_meas)
    assert out.f_rho_missed.shape == (num_po,)
    assert out.xi_enh.shape == out.f_omega.shape == out.f_omega_logit.shape == (num_meas,)
    assert bool(((out.f_omega > 0) & (out.f_omega < 1)).all()) and bool((out.xi_enh >= 1).all())
    assert bool((out.f_rho[~mask] == 0).all()) and bool((out.beta_enh >= 0).all())
    assert out.beta_enh.dtype == data["beta"].dtype
    nets.eval()  # inference: f_omega thresholded at 0.5
    sharp = run(nets, data)
    assert set(sharp.f_omega.tolist()) <= {0.0, 1.0}
    assert torch.equal(sharp.f_omega, (sharp.f_omega_logit >= 0).to(sharp.f_omega.dtype))


def test_the_messages_bp_passes_inside_the_networks_give_the_trackers_association_marginals():
    data = inputs(5, 6, seed=7)
    beta_hat = normalise_beta(data["beta"])
    pair_index = (beta_hat[:, 1:] > 0).nonzero()
    b0, b_pairs = beta_hat[:, 0], beta_hat[:, 1:][pair_index[:, 0], pair_index[:, 1]]
    _, nu = pair_messages(b0, b_pairs, pair_index, data["xi"], 200)
    p0, p_pairs = pair_marginals(b0, b_pairs, pair_index, nu)
    p_legacy, _ = association_marginals(data["beta"], data["xi"], 200)
    torch.testing.assert_close(p0, p_legacy[:, 0])
    torch.testing.assert_close(p_pairs, p_legacy[:, 1:][pair_index[:, 0], pair_index[:, 1]])
    # a warm start from converged messages stays at the fixed point
    _, again = pair_messages(b0, b_pairs, pair_index, data["xi"], 1, nu)
    torch.testing.assert_close(again, nu)


def test_the_correction_of_beta_0_moves_the_association_marginals_as_computed_by_hand():
    """NEBP adds relu(f_rho^{i0}) to the missed-detection entry beta_hat_i(0); on one PO and one measurement
    (a tree: BP is exact) p(a = 1) = (b1 / xi) / (b0 + c + b1 / xi)."""
    data = inputs(1, 1, seed=3)
    data["beta"] = torch.tensor([[0.3, 0.9]], dtype=D)
    data["xi"] = torch.tensor([2.5], dtype=D)
    nets = nebp(false_alarm=None)
    constant_head(nets.affinity_head, -1.0)  # relu(f_rho^{ij}) = 0: only the a = 0 entry moves
    b0, b1, xi = 0.25, 0.75, 2.5  # the row normalised
    previous = None
    for c in (0.0, 0.75, 2.0):  # exact in float32, the networks' dtype
        constant_head(nets.missed_head, c)
        out = run(nets, data)
        assert float(out.f_rho_missed[0].detach()) == c
        torch.testing.assert_close(out.beta_enh, torch.tensor([[b0 + c, b1]], dtype=D))
        p_legacy, p_new = (t.detach() for t in association_marginals(out.beta_enh, out.xi_enh))
        expected = (b1 / xi) / (b0 + c + b1 / xi)
        assert float(p_legacy[0, 1]) == pytest.approx(expected, rel=1e-9)
        assert float(p_legacy[0, 0]) == pytest.approx(1 - expected, rel=1e-9)
        assert float(p_new[0]) == pytest.approx(xi / (xi + b1 / (b0 + c)), rel=1e-9)
        assert previous is None or float(p_legacy[0, 1]) < previous  # a larger beta(0): a less likely association
        previous = float(p_legacy[0, 1])
    constant_head(nets.missed_head, -0.5)  # a negative correction leaves beta(0) as it is
    torch.testing.assert_close(run(nets, data).beta_enh, torch.tensor([[b0, b1]], dtype=D))


def test_l_r_is_the_cross_entropy_of_the_true_associations_with_the_missed_pos_down_weighted():
    """Two POs, two measurements: PO 0 generated measurement 1 (gated), PO 1 none; a true pair outside the gate
    is left out."""
    p_legacy = torch.tensor([[0.2, 0.3, 0.5], [0.6, 0.1, 0.3]], dtype=D)
    target = torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=D)
    mask = torch.tensor([[True, True], [True, False]])
    expected = -(math.log(0.5) + 0.01 * math.log(0.6)) / 2
    assert float(association_loss(p_legacy, target, mask)) == pytest.approx(expected, rel=1e-12)
    assert float(association_loss(p_legacy, target, mask, missed_weight=1.0)) == pytest.approx(
        -(math.log(0.5) + math.log(0.6)) / 2, rel=1e-12)
    assert float(association_loss(p_legacy, target, torch.tensor([[True, False], [True, True]]))) == pytest.approx(
        -0.01 * math.log(0.6) / 2, rel=1e-12)
    with pytest.raises(ValueError, match="association_loss"):
        association_loss(p_legacy[:, :2], target, mask)


def test_the_false_alarm_network_reads_the_score_and_scales_the_new_po_and_legacy_messages_of_its_measurement():
    data = inputs(4, 5, seed=2)
    nets = nebp()
    constant_head(nets.affinity_head, -1.0)
    constant_head(nets.missed_head, -1.0)  # no correction: the enhancement is f_omega's alone
    out = run(nets, data)
    beta_hat = normalise_beta(data["beta"])
    f = out.f_omega
    torch.testing.assert_close(out.beta_enh[:, 1:], f * beta_hat[:, 1:])
    torch.testing.assert_close(out.beta_enh[:, 0], beta_hat[:, 0])
    torch.testing.assert_close(out.xi_enh, 1 + f * (data["xi"] - 1))
    # the score is an input: another score, another f_omega (of that measurement only)
    det = data["det"]
    rescored = dict(data, det=type(det)(**{**vars(det), "score": det.score.clone().index_fill_(0, torch.tensor([1]),
                                                                                               0.99)}))
    again = run(nets, rescored)
    changed = (again.f_omega != out.f_omega).tolist()
    assert changed[1] and not any(changed[:1] + changed[2:])
    assert not nebp(false_alarm=dict(inputs=["shape", "class"])).false_alarm_net[0].in_features \
        == nets.false_alarm_net[0].in_features
    # at inference: f_omega thresholded at t, or a sigmoid of sharpness s around logit(t)
    nets.eval()
    for threshold, sharpness in ((0.5, None), (0.3, None), (0.6, 4.0)):
        nets.false_alarm_threshold, nets.false_alarm_sharpness = threshold, sharpness
        sharp = run(nets, data)
        shift = math.log(threshold / (1 - threshold))
        expected = ((sharp.f_omega_logit >= shift).to(D) if sharpness is None
                    else torch.sigmoid(sharpness * (sharp.f_omega_logit - shift)).to(D))
        torch.testing.assert_close(sharp.f_omega, expected)
        torch.testing.assert_close(sharp.xi_enh, 1 + sharp.f_omega * (data["xi"] - 1))
        torch.testing.assert_close(sharp.beta_enh[:, 1:], sharp.f_omega * beta_hat[:, 1:])
    torch.testing.assert_close(sharp.f_omega_logit, out.f_omega_logit)  # L_F reads the raw logit


def test_the_class_conditions_every_output_and_the_losses_train_the_class_embedding():
    data = inputs(4, 5, seed=5)
    nets = nebp()
    nets.init_near_bp(affinity_bias=0.5, false_alarm_bias=0.0)  # relu(f_rho) > 0: the corrections pass gradients
    car, truck = run(nets, data, "car"), run(nets, data, "truck")
    for field in ("f_rho", "f_rho_missed", "f_omega_logit"):
        assert not torch.equal(getattr(car, field), getattr(truck, field)), field
    mask = data["beta"][:, 1:] > 0
    target = torch.rand(mask.shape, generator=torch.Generator().manual_seed(5)) > 0.7
    p_legacy, _ = association_marginals(car.beta_enh, car.xi_enh)
    loss = affinity_loss(car.f_rho[mask], target[mask]).total + association_loss(p_legacy, target, mask) \
        + false_alarm_loss(car.f_omega, data["det"].score > 0.5, u=0.5, logit=car.f_omega_logit).total
    loss.backward()
    grad = nets.class_embedding.weight.grad
    used = TRACKING_CLASSES.index("car")
    assert float(grad[used].abs().sum()) > 0
    assert float(grad[[k for k in range(len(TRACKING_CLASSES)) if k != used]].abs().sum()) == 0
    for name, parameter in nets.named_parameters():  # every parameter learns from L_A, L_F and L_R
        assert parameter.grad is not None and float(parameter.grad.abs().sum()) > 0, name
    assert {"motion_net", "appearance_net", "edge_net", "po_net", "meas_net", "affinity_head", "missed_head",
            "false_alarm_net", "class_embedding", "encoder"} <= {n.split(".")[0] for n, _ in nets.named_parameters()}
    assert nets.encoder.heat is None  # NEBP's node features: motion and the BEV shape feature


def test_one_call_on_the_stacked_classes_of_a_frame_equals_one_call_per_class():
    nets = nebp()
    parts = [(inputs(3, 4, seed=1), "car"), (inputs(2, 3, seed=2), "pedestrian")]
    single = [run(nets, data, name) for data, name in parts]
    feats = [features(nets, data, name) for data, name in parts]
    po = PoFeatures(**{k: torch.cat([getattr(f[0], k) for f in feats]) for k in ("motion", "box", "shape")},
                    class_index=torch.cat([torch.full((len(f[0]),), TRACKING_CLASSES.index(n)) for f, (_, n)
                                           in zip(feats, parts)]))
    meas = MeasurementFeatures(**{k: torch.cat([getattr(f[1], k) for f in feats])
                                  for k in ("motion", "box", "shape", "score", "class_index")})
    beta = torch.zeros(5, 8, dtype=D)
    beta[:3, 0], beta[3:, 0] = parts[0][0]["beta"][:, 0], parts[1][0]["beta"][:, 0]
    beta[:3, 1:5], beta[3:, 5:] = parts[0][0]["beta"][:, 1:], parts[1][0]["beta"][:, 1:]
    xi = torch.cat([parts[0][0]["xi"], parts[1][0]["xi"]])
    joint = nets(beta, xi, po, meas, beta[:, 1:] > 0)
    blocks = ((slice(0, 3), slice(0, 4)), (slice(3, 5), slice(4, 7)))
    for (rows, cols), out in zip(blocks, single):
        torch.testing.assert_close(joint.f_rho[rows, cols], out.f_rho, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(joint.f_rho_missed[rows], out.f_rho_missed, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(joint.f_omega[cols], out.f_omega, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(joint.xi_enh[cols], out.xi_enh, rtol=1e-5, atol=1e-6)
        block = torch.cat([joint.beta_enh[rows, :1], joint.beta_enh[rows, 1:][:, cols]], 1)
        torch.testing.assert_close(block / block.sum(1, keepdim=True),
                                   out.beta_enh / out.beta_enh.sum(1, keepdim=True), rtol=1e-5, atol=1e-6)


def test_reordering_pos_and_measurements_reorders_the_outputs():
    nets = nebp()
    data = inputs(5, 6, seed=2)
    out = run(nets, data)
    rows, cols = torch.tensor([3, 0, 4, 2, 1]), torch.tensor([5, 2, 0, 1, 4, 3])
    det = data["det"]
    permuted = dict(data, beta=torch.cat([data["beta"][rows, :1], data["beta"][rows][:, 1 + cols]], dim=1),
                    xi=data["xi"][cols], po_motion=data["po_motion"][rows], po_box=data["po_box"][rows],
                    det=type(det)(**{k: v[cols] if isinstance(v, torch.Tensor) else v for k, v in vars(det).items()}),
                    po_patches=tuple(p[rows] for p in data["po_patches"]),
                    meas_patches=tuple(p[cols] for p in data["meas_patches"]))
    again = run(nets, permuted)
    torch.testing.assert_close(again.f_rho, out.f_rho[rows][:, cols], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(again.f_rho_missed, out.f_rho_missed[rows], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(again.f_omega, out.f_omega[cols], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(again.beta_enh, torch.cat([out.beta_enh[rows, :1], out.beta_enh[rows][:, 1 + cols]], 1),
                               rtol=1e-5, atol=1e-6)
    assert float((again.f_rho - out.f_rho).detach().abs().max()) > 0  # the outputs depend on the pair


@pytest.mark.parametrize("affinity_pairs", ["gated", "all"])
def test_pairs_outside_the_gate_keep_a_zero_message_however_large_the_affinity(affinity_pairs):
    nets = nebp(gnn=dict(pairs=affinity_pairs))
    nets.init_near_bp(affinity_bias=5.0, false_alarm_bias=0.0)  # relu(f_rho) > 0 on every pair
    data = inputs(4, 5, seed=1)
    mask = data["beta"][:, 1:] > 0
    assert bool((~mask).any()) and bool(mask.any())
    out = run(nets, data)
    assert bool((out.beta_enh[:, 1:][~mask] == 0).all())
    assert bool((out.f_rho[mask] > 0).all()) and bool((out.beta_enh[:, 1:][mask] > 0).all())
    assert bool((out.f_rho[~mask] > 0).all()) == (affinity_pairs == "all")  # scored (for L_A), not applied


def test_bp_messages_enter_the_gnn_only_with_the_bp_feature():
    data = inputs(3, 4, seed=3)
    scaled = data["beta"] * torch.tensor([1.0, 1.0, 3.0, 1.0, 1.0], dtype=D)
    for use_bp, changes in ((True, True), (False, False)):
        nets = nebp(gnn=dict(features=["motion", "shape", "class"] + ["bp"] * use_bp))
        a, b = run(nets, data).f_rho_missed, run(nets, data, beta=scaled).f_rho_missed
        assert (not torch.equal(a, b)) == changes, use_bp


def test_the_networks_come_from_the_config_and_bad_values_name_their_key(tmp_path):
    from nebp_lightning.components import build
    from nebp_lightning.nn.encoder import BevInputs

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=nebp", f"paths.output_dir={tmp_path}",
                                          f"paths.root_dir={ROOT}"])
    assert cfg.task_name == "nebp" and list(cfg.tags) == ["nebp"]
    nets = build(cfg.model.networks)(bev=BevInputs(), u=0.5)
    assert isinstance(nets, NebpNetworks) and nets.gnn_passes == cfg.model.networks.gnn.passes
    assert nets.encoder.heat is None and nets.false_alarm_class and nets.node_class
    for key, make in (("gnn.passes", lambda: Gnn(passes=0)), ("gnn.pairs", lambda: Gnn(pairs="near")),
                      ("false_alarm.threshold", lambda: NebpFalseAlarm(threshold=1.0)),
                      ("false_alarm.sharpness", lambda: NebpFalseAlarm(sharpness=0.0)),
                      ("gnn.features", lambda: nebp(gnn=dict(features=["bp", "class"]))),
                      ("false_alarm.inputs", lambda: nebp(false_alarm=dict(inputs=["heat"]))),
                      ("class_dim", lambda: nebp(class_dim=-1))):
        with pytest.raises(ConfigError, match=f"model.networks.{key}"):
            make()


def test_the_training_step_of_model_nebp_trains_l_a_l_f_and_the_row_through_l_r(data_cache, tmp_path):
    """One window of experiment=nebp, as train.py builds it: L_A over the gated pairs, L_F over the measurements,
    L_R over the association marginals, which trains the correction of beta_i(0)."""
    import hydra

    from nebp_lightning.cli import make_datamodule, to_plain
    from nebp_lightning.lit.enhancer import make_bev_source

    cfg = compose_train(["experiment=nebp", "model.init_bias.affinity=0.5"], tmp_path)
    datamodule = make_datamodule(cfg)
    datamodule.setup("fit")
    module = hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker), class_params={}, bev_available=True)
    module.bev = make_bev_source(datamodule.bev, datamodule.dataroot)
    window = next(iter(datamodule.train_dataloader()))
    terms = module.unroll(window)
    assert {"L_A", "L_A1", "L_A2", "L_F", "L_F1", "L_F2", "L_R", "loss"} <= set(terms)
    torch.testing.assert_close(terms["loss"], terms["L_A"] + terms["L_F"] + terms["L_R"])

    def gradient(term, part):
        module.zero_grad()
        term.backward(retain_graph=True)
        grads = [p.grad for n, p in module.networks.named_parameters() if n.startswith(part)]
        return sum(0.0 if g is None else float(g.abs().sum()) for g in grads)

    assert gradient(terms["L_R"], "missed_head") > 0  # (L_A reaches it only across frames, through the beliefs)
    for part in ("affinity_head", "missed_head", "false_alarm_net", "class_embedding", "encoder"):
        assert gradient(terms["loss"], part) > 0, part


@pytest.mark.slow
def test_a_trained_nebp_checkpoint_is_rebuilt_by_eval_and_reproduces_validation(data_cache, tmp_path):
    from nebp_lightning.cli import run_eval, run_train
    from nebp_lightning.lit.checkpoint import load_module

    out = tmp_path / "train"
    validation = run_train(compose_train(["experiment=nebp", "data.test_split=null"], out), out)
    (best,) = (out / "checkpoints").glob("epoch_*.ckpt")
    assert isinstance(load_module(best, None, None).networks, NebpNetworks)
    evaluated = tmp_path / "eval"
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("eval", overrides=["experiment=nebp", f"ckpt_path={best}", *TINY[:5], "progress=false",
                                         "eval.fast=true", f"paths.output_dir={evaluated}", f"paths.root_dir={ROOT}"])
    assert run_eval(cfg, evaluated)["amota"] == validation["amota"]
