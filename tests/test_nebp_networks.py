"""The NEBP networks (Table II row NEBP): shapes, gradients, permutation equivariance, gating, configs and
the train -> checkpoint -> eval.py round trip of experiment=nebp."""

import pytest
import torch
from hydra import compose, initialize_config_dir

from nebp_lightning.cli import CONFIG_DIR
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn import NebpNetworks, NebpPlusNetworks, affinity_loss, build_networks, false_alarm_loss
from test_nn_networks import features, inputs
from test_train import ROOT, TINY, compose_train

TINY_GNN = dict(encoder_conv_channels=(4, 4), encoder_hidden=(16,), node_dim=8, edge_dim=4, gnn_hidden=(8,))


def nebp(**kwargs):
    torch.manual_seed(0)
    return NebpNetworks(**{**TINY_GNN, **kwargs})


@pytest.mark.parametrize("num_po,num_meas", [(3, 4), (0, 4), (3, 0), (0, 0), (1, 1)])
def test_outputs_have_the_shapes_of_the_factor_graph(num_po, num_meas):
    nets = nebp()
    data = inputs(num_po, num_meas)
    mask = data["beta"][:, 1:] > 0
    out = nets(data["beta"], data["xi"], *features(nets, data), mask)
    assert out.beta_enh.shape == (num_po, num_meas + 1) and out.f_rho.shape == (num_po, num_meas)
    assert out.xi_enh.shape == out.f_omega.shape == out.f_omega_logit.shape == (num_meas,)
    assert bool(((out.f_omega > 0) & (out.f_omega < 1)).all()) and bool((out.xi_enh >= 1).all())
    assert bool((out.f_rho[~mask] == 0).all())
    assert out.beta_enh.dtype == data["beta"].dtype


def test_gradients_of_l_a_and_l_f_reach_every_parameter():
    nets = nebp()
    data = inputs(4, 5, seed=4)
    mask = data["beta"][:, 1:] > 0
    out = nets(data["beta"], data["xi"], *features(nets, data), mask)
    target = torch.rand(mask.shape, generator=torch.Generator().manual_seed(5)) > 0.7
    loss = affinity_loss(out.f_rho[mask], target[mask]).total \
        + false_alarm_loss(out.f_omega, data["det"].score > 0.5, u=0.5, logit=out.f_omega_logit).total
    loss.backward()
    names = [name for name, _ in nets.named_parameters()]
    for part in ("encoder.shape", "encoder.heat", "motion_net", "appearance_net", "edge_net", "po_net", "meas_net",
                 "affinity_head", "false_alarm_head"):
        assert any(n.startswith(part) for n in names), part
    for name, parameter in nets.named_parameters():
        assert parameter.grad is not None and float(parameter.grad.abs().sum()) > 0, name


def test_reordering_pos_and_measurements_reorders_the_outputs():
    nets = nebp()
    data = inputs(5, 6, seed=2)
    mask = data["beta"][:, 1:] > 0
    out = nets(data["beta"], data["xi"], *features(nets, data), mask)
    rows, cols = torch.tensor([3, 0, 4, 2, 1]), torch.tensor([5, 2, 0, 1, 4, 3])
    det = data["det"]
    permuted = dict(data, beta=torch.cat([data["beta"][rows, :1], data["beta"][rows][:, 1 + cols]], dim=1),
                    xi=data["xi"][cols], po_motion=data["po_motion"][rows], po_box=data["po_box"][rows],
                    det=type(det)(**{k: v[cols] if isinstance(v, torch.Tensor) else v for k, v in vars(det).items()}),
                    po_patches=tuple(p[rows] for p in data["po_patches"]),
                    meas_patches=tuple(p[cols] for p in data["meas_patches"]))
    again = nets(permuted["beta"], permuted["xi"], *features(nets, permuted), mask[rows][:, cols])
    torch.testing.assert_close(again.f_rho, out.f_rho[rows][:, cols], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(again.f_omega, out.f_omega[cols], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(again.beta_enh, torch.cat([out.beta_enh[rows, :1], out.beta_enh[rows][:, 1 + cols]], 1),
                               rtol=1e-5, atol=1e-6)
    assert float((again.f_rho - out.f_rho).detach().abs().max()) > 0  # the outputs depend on the pair, not a constant


def test_gated_out_pairs_keep_a_zero_message_however_large_the_affinity():
    nets = nebp()
    nets.init_near_bp(affinity_bias=5.0, false_alarm_bias=0.0)  # relu(f_rho) > 0 on every pair
    data = inputs(4, 5, seed=1)
    mask = data["beta"][:, 1:] > 0
    assert bool((~mask).any()) and bool(mask.any())
    out = nets(data["beta"], data["xi"], *features(nets, data), mask)
    assert bool((out.beta_enh[:, 1:][~mask] == 0).all())
    assert bool((out.f_rho[mask] > 0).all()) and bool((out.beta_enh[:, 1:][mask] > 0).all())


def test_bp_messages_enter_the_gnn_only_with_use_bp():
    data = inputs(3, 4, seed=3)
    mask = data["beta"][:, 1:] > 0
    scaled = data["beta"] * torch.tensor([1.0, 1.0, 3.0, 1.0, 1.0], dtype=data["beta"].dtype)
    for use_bp, changes in ((True, True), (False, False)):
        nets = nebp(use_bp=use_bp)
        a = nets(data["beta"], data["xi"], *features(nets, data), mask).f_omega
        b = nets(scaled, data["xi"], *features(nets, data), mask).f_omega
        assert (not torch.equal(a, b)) == changes, use_bp


def test_the_architecture_comes_from_the_config_and_bad_keys_name_themselves(tmp_path):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=nebp", f"paths.output_dir={tmp_path}",
                                          f"paths.root_dir={ROOT}"])
    assert cfg.task_name == "nebp" and list(cfg.tags) == ["nebp"] and cfg.model.architecture == "nebp"
    nets = build_networks(cfg.model.architecture, dict(cfg.model.networks))
    assert isinstance(nets, NebpNetworks) and nets.gnn_iterations == cfg.model.networks.gnn_iterations
    assert isinstance(build_networks("nebp_plus", dict(cfg.model.networks)), NebpPlusNetworks)
    with pytest.raises(ConfigError, match="model.architecture='gnn'"):
        build_networks("gnn", {})
    with pytest.raises(ConfigError, match="model.networks.node_dimension"):
        build_networks("nebp", {"node_dimension": 8})
    with pytest.raises(ConfigError, match="model.networks.gnn_iterations"):
        NebpNetworks(gnn_iterations=0)


@pytest.mark.slow
def test_a_trained_nebp_checkpoint_is_rebuilt_by_eval_and_reproduces_validation(data_cache, tmp_path):
    from nebp_lightning.cli import run_eval, run_train
    from nebp_lightning.lit.module import load_module

    out = tmp_path / "train"
    validation = run_train(compose_train(["experiment=nebp", "data.test_split=null"], out), out)
    (best,) = (out / "checkpoints").glob("epoch_*.ckpt")
    assert isinstance(load_module(best, None, None).networks, NebpNetworks)
    evaluated = tmp_path / "eval"
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("eval", overrides=["experiment=nebp", f"ckpt_path={best}", *TINY[:5], "progress=false",
                                         "eval.fast=true", f"paths.output_dir={evaluated}", f"paths.root_dir={ROOT}"])
    assert run_eval(cfg, evaluated)["amota"] == validation["amota"]
