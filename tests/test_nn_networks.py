"""The NEBP+ networks: output shapes and ranges, feature switches (Table II), wiring, gradients."""

import math
import warnings
from functools import partial

import pytest
import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.nn.features import PROXIMITY_EXISTENCE, PROXIMITY_MAX_DISTANCE, legacy_proximity
from nebp_lightning.nn import (TABLE_II_ROWS, AffinityNetwork, BevEncoder, BevInputs, ClutterNetwork,
                               FalseAlarmNetwork, MeasurementFeatures, NebpPlusNetworks, PoFeatures, affinity_loss,
                               false_alarm_loss, normalise_beta)

D = torch.float64
SIZES = {"encoder": dict(conv_channels=(4, 4), hidden=(16,)),
         "affinity": dict(similarity_hidden=(8,), weight_hidden=(16,), affinity_hidden=(4,)),
         "false_alarm": dict(hidden=(8,))}
COMPONENTS = {"encoder": BevEncoder, "affinity": AffinityNetwork, "false_alarm": FalseAlarmNetwork,
              "clutter": ClutterNetwork}
SMALL = {name: partial(COMPONENTS[name], **sizes) for name, sizes in SIZES.items()}  # for from_table_row


def small(bev=BevInputs(), **changes):
    """NebpPlusNetworks of small layers; `changes`: a component's keyword arguments (a dict) or None (off); the
    clutter network is off unless given."""
    factories = {}
    for name, cls in COMPONENTS.items():
        change = changes.get(name, {} if name in SIZES else None)
        factories[name] = None if change is None else partial(cls, **{**SIZES.get(name, {}), **change})
    return NebpPlusNetworks(**factories, bev=bev)


def inputs(num_po=3, num_meas=4, seed=0, patch_size=8):
    """Random tracker outputs and BEV patches of one class and frame; some pairs gated out."""
    gen = torch.Generator().manual_seed(seed)
    beta = torch.rand(num_po, num_meas + 1, dtype=D, generator=gen)
    beta[:, 1:] *= torch.rand(num_po, num_meas, generator=gen, dtype=D) > 0.3
    return dict(
        beta=beta, xi=1 + 3 * torch.rand(num_meas, dtype=D, generator=gen),
        po_motion=100 + torch.randn(num_po, 4, dtype=D, generator=gen), po_box=1 + torch.rand(num_po, 3, dtype=D),
        det=ClassDetections(z=100 + torch.randn(num_meas, 4, dtype=D, generator=gen),
                            size=1 + torch.rand(num_meas, 3, dtype=D, generator=gen), height=torch.zeros(num_meas),
                            yaw=torch.zeros(num_meas), score=torch.rand(num_meas, dtype=D, generator=gen)),
        po_patches=(torch.randn(num_po, 64, patch_size, patch_size, generator=gen),
                    torch.randn(num_po, 32, patch_size, patch_size, generator=gen)),
        meas_patches=(torch.randn(num_meas, 64, patch_size, patch_size, generator=gen),
                      torch.randn(num_meas, 32, patch_size, patch_size, generator=gen)),
    )


def features(nets, data, bev=True):
    po = nets.po_features(data["po_motion"], data["po_box"], *(data["po_patches"] if bev else (None, None)))
    meas = nets.measurement_features(data["det"], *(data["meas_patches"] if bev else (None, None)))
    return po, meas


@pytest.mark.parametrize("patch_size, n", [(8, 5), (5, 1), (8, 0)])
def test_bev_encoder_output_shapes(patch_size, n):
    encoder = BevEncoder(patch_size=patch_size, conv_channels=(4, 4), hidden=(16,))
    shape, heat = encoder(torch.randn(n, 64, patch_size, patch_size), torch.randn(n, 32, patch_size, patch_size))
    assert shape.shape == (n, 64) and heat.shape == (n, 32)
    assert bool(torch.isfinite(shape).all() and torch.isfinite(heat).all())


def test_encoder_statistics_hand_each_channel_max_and_mean_to_the_mlp():
    """encoder.statistics=true: the MLP's input is the conv trunk followed by the per-channel max and mean of the
    patch, so a peak anywhere in a channel moves the feature even with the convolutions zeroed."""
    torch.manual_seed(0)
    plain, pooled = (BevEncoder(conv_channels=(4, 4), hidden=(16,), statistics=on).heat for on in (False, True))
    assert pooled.mlp[0].in_features == plain.mlp[0].in_features + 2 * 32
    patch = torch.randn(3, 32, 8, 8)
    first = pooled.mlp[0]
    expected_input = torch.cat([pooled.conv(patch), patch.amax(dim=(2, 3)), patch.mean(dim=(2, 3))], dim=1)
    captured = []
    handle = first.register_forward_hook(lambda module, args, out: captured.append(args[0]))
    pooled(patch)
    handle.remove()
    assert torch.equal(captured[0], expected_input)
    for layer in pooled.conv:
        if isinstance(layer, torch.nn.Conv2d):
            torch.nn.init.zeros_(layer.weight), torch.nn.init.zeros_(layer.bias)
    peaked = patch.clone()
    peaked[0, 5, 7, 0] = 50.0
    moved = pooled(peaked) != pooled(patch)
    assert bool(moved[0].any()) and not bool(moved[1:].any())
    nets = small(encoder=dict(statistics=True))
    assert nets.encoder.shape.statistics and nets.encoder.heat.statistics
    assert not small().encoder.heat.statistics  # the paper


def test_heat_class_aligned_encodes_the_reordered_heat_patch():
    """heat_class_aligned: the heat feature of a class-c patch is the encoder's output on class_aligned_heat of
    it (the POs' and the measurements' alike); without the class the encoder refuses."""
    from nebp_lightning.data.bev import class_aligned_heat

    torch.manual_seed(0)
    data = inputs()
    nets = small(encoder=dict(heat_class_aligned=True))
    plain = small(encoder=dict(heat_class_aligned=False))
    plain.load_state_dict(nets.state_dict())
    truck = torch.full((4,), TRACKING_CLASSES.index("truck"), dtype=torch.long)
    meas = nets.measurement_features(data["det"], *data["meas_patches"], class_name="truck")
    shape, heat = data["meas_patches"]
    expected = plain.measurement_features(data["det"], shape, class_aligned_heat(heat, truck), class_name="truck")
    torch.testing.assert_close(meas.heat, expected.heat)
    torch.testing.assert_close(meas.shape, expected.shape)
    unaligned = plain.measurement_features(data["det"], *data["meas_patches"], class_name="truck")
    assert not torch.allclose(meas.heat, unaligned.heat)
    po = nets.po_features(data["po_motion"], data["po_box"], *data["po_patches"], class_name="truck")
    po_expected = plain.po_features(data["po_motion"], data["po_box"], data["po_patches"][0],
                                    class_aligned_heat(data["po_patches"][1], truck[:3]))
    torch.testing.assert_close(po.heat, po_expected.heat)
    with pytest.raises(ValueError, match="needs the class index of every heat patch"):
        nets.measurement_features(data["det"], *data["meas_patches"])
    with pytest.warns(UserWarning, match="no BEV feature maps"):
        assert small(encoder=dict(heat_class_aligned=True), bev=BevInputs(available=False)).encoder is None
    assert not small(encoder=dict(maps=["shape"], heat_class_aligned=True),
                     affinity=dict(features=["motion", "shape"]), false_alarm=None).encoder.heat_class_aligned


def test_bev_encoder_rejects_wrong_patches():
    encoder = BevEncoder(conv_channels=(4, 4), hidden=(16,))
    with pytest.raises(ValueError, match=r"shape_patch must have shape \[N, 64, 8, 8\]"):
        encoder(torch.randn(2, 64, 6, 6), torch.randn(2, 32, 8, 8))
    with pytest.raises(ValueError, match="heat_patch is None"):
        encoder(torch.randn(2, 64, 8, 8), None)


@pytest.mark.parametrize("row", sorted(TABLE_II_ROWS))
@pytest.mark.parametrize("num_po, num_meas", [(3, 4), (0, 2), (2, 0)])
def test_every_table_row_builds_and_gives_valid_coefficients(row, num_po, num_meas):
    nets = NebpPlusNetworks.from_table_row(row, **SMALL)
    data = inputs(num_po, num_meas)
    po, meas = features(nets, data)
    mask = data["beta"][:, 1:] > 0
    out = nets(data["beta"], data["xi"], po, meas, mask)
    assert out.beta_enh.shape == (num_po, num_meas + 1) and out.xi_enh.shape == (num_meas,)
    assert out.f_rho.shape == (num_po, num_meas) and out.f_omega.shape == (num_meas,)
    assert out.f_rho.dtype == D and out.f_omega.dtype == D
    assert bool(torch.isfinite(out.beta_enh).all() and (out.beta_enh >= 0).all())
    assert bool((out.xi_enh >= 1).all())
    assert bool((out.f_rho[~mask] == 0).all())
    if TABLE_II_ROWS[row]["false_alarm"]:
        assert bool(((out.f_omega > 0) & (out.f_omega < 1)).all())
        torch.testing.assert_close(out.f_omega, torch.sigmoid(out.f_omega_logit.to(D)))
    else:
        assert torch.equal(out.f_omega, torch.ones(num_meas, dtype=D)) and out.f_omega_logit is None
    if TABLE_II_ROWS[row]["affinity"] is None:
        assert torch.equal(out.f_rho, torch.zeros(num_po, num_meas, dtype=D))
    f_rho, f_omega = nets.coefficients(po, meas, data["beta"], mask)
    torch.testing.assert_close(f_rho, out.f_rho)
    torch.testing.assert_close(f_omega, out.f_omega)


@pytest.mark.parametrize("listed, omega_in, similarities", [
    (TABLE_II_ROWS["nebp_plus"]["affinity"], 103, ("motion", "box", "shape", "heat", "bp")),
    (TABLE_II_ROWS["affinity_motion_bp"]["affinity"], 4, ("motion", "bp")),
    (TABLE_II_ROWS["affinity_shape_bp"]["affinity"], 96, ("shape", "heat", "bp")),
    (["heat", "box", "motion"], 39, ("motion", "box", "heat")),  # the paper's order whatever the list's
])
def test_weight_network_size_follows_the_features(listed, omega_in, similarities):
    nets = small(affinity=dict(features=listed))
    d_w = nets.affinity.weight_net
    assert (d_w[0].in_features, d_w[-1].out_features) == (omega_in, len(similarities))
    assert nets.affinity.similarities == similarities
    omegas = []
    for seed, num_po in ((0, 3), (1, 5)):  # two calls (two classes of a window): the mean over all their pairs
        data = inputs(num_po=num_po, seed=seed)
        po, meas = features(nets, data)
        pair_index = (data["beta"][:, 1:] > 0).nonzero()
        diffs = nets.affinity.differences(po, meas, pair_index)
        omegas.append(torch.sigmoid(nets.affinity.weight_net(torch.cat([diffs[n] for n in nets.affinity.features], 1))))
        nets(data["beta"], data["xi"], po, meas)
    weights = nets.fusion_weights()
    assert tuple(weights) == similarities and all(0 < w < 1 for w in weights.values())
    expected = torch.cat(omegas).mean(0)
    assert list(weights.values()) == pytest.approx(expected.tolist(), rel=1e-6)
    assert nets.fusion_weights() == {}  # read once per training step
    nets.eval()
    nets(data["beta"], data["xi"], po, meas)
    assert nets.fusion_weights() == {}  # validation calls are not training steps


def test_affinity_network_matches_its_equations_pair_by_pair():
    torch.manual_seed(1)
    net = AffinityNetwork(similarity_hidden=(8,), weight_hidden=(16,), affinity_hidden=(4,), motion_scale=2.0)
    assert net.similarities == ("motion", "box", "shape", "heat", "bp")
    gen = torch.Generator().manual_seed(2)
    po = PoFeatures(*(torch.randn(2, d, dtype=D, generator=gen) for d in (4, 3, 64, 32)))
    meas = MeasurementFeatures(*(torch.randn(3, d, dtype=D, generator=gen) for d in (4, 3, 64, 32)))
    pairs = torch.tensor([[1, 2], [0, 0], [1, 0]])
    beta_hat = torch.tensor([0.7, 0.1, 0.25])
    f_rho = net(po, meas, beta_hat, pairs)
    assert f_rho.shape == (3,)
    for k, (i, j) in enumerate(pairs.tolist()):
        l_m = ((po.motion[i] - meas.motion[j]) / 2.0).float()
        l_b, l_s, l_h = ((getattr(po, n)[i] - getattr(meas, n)[j]).float() for n in ("box", "shape", "heat"))
        r = torch.cat([net.similarity_nets["motion"](l_m), net.similarity_nets["box"](l_b),
                       net.similarity_nets["shape"](l_s), net.similarity_nets["heat"](l_h), beta_hat[k:k + 1]])
        omega = torch.sigmoid(net.weight_net(torch.cat([l_m, l_b, l_s, l_h])))
        torch.testing.assert_close(f_rho[k], net.affinity_net((omega * r).sum().unsqueeze(0))[0])
        # A pair's coefficient does not depend on which other pairs are scored with it.
        torch.testing.assert_close(net(po, meas, beta_hat[k:k + 1], pairs[k:k + 1])[0], f_rho[k])


def test_false_alarm_network_inputs_follow_the_list():
    gen = torch.Generator().manual_seed(3)
    meas = MeasurementFeatures(*(torch.randn(5, d, dtype=D, generator=gen) for d in (4, 3, 64, 32)),
                               score=torch.rand(5, dtype=D, generator=gen))
    for inputs, width, used in ((["box", "shape", "heat"], 99, ("box", "shape", "heat")), (["box"], 3, ("box",)),
                                (["score", "box"], 4, ("box", "score"))):  # the paper's order whatever the list's
        net = FalseAlarmNetwork(inputs, hidden=(8,))
        assert net.net[0].in_features == width and net.inputs == used
        f_omega = net(meas)
        assert f_omega.shape == (5,) and bool(((f_omega > 0) & (f_omega < 1)).all())
    with pytest.raises(ValueError, match="inputs: at least one of"):
        FalseAlarmNetwork([])
    with pytest.raises(ValueError, match=r"'scor' is not one of .*; did you mean score\?"):
        FalseAlarmNetwork(["box", "scor"])


def test_measurement_features_carry_the_class():
    det = inputs(num_meas=3)["det"]
    meas = MeasurementFeatures.from_detections(det, class_name="truck")
    assert meas.class_index.tolist() == [6, 6, 6]  # TRACKING_CLASSES.index("truck")
    assert MeasurementFeatures.from_detections(det).class_index is None
    with pytest.raises(ValueError, match="tram"):
        MeasurementFeatures.from_detections(det, class_name="tram")


def test_false_alarm_network_class_input():
    det = inputs(num_meas=4)["det"]
    net = FalseAlarmNetwork(["box", "class"], hidden=(8,)).double()
    assert net.net[0].in_features == 3 + 7
    meas = MeasurementFeatures.from_detections(det, class_name="car")
    one_hot = torch.zeros(4, 7, dtype=D)
    one_hot[:, 2] = 1.0
    torch.testing.assert_close(net.logit(meas), net.net(torch.cat([det.size, one_hot], dim=1)).squeeze(1))
    # The same boxes claimed by another class get other coefficients: the class reaches the network.
    other = MeasurementFeatures.from_detections(det, class_name="pedestrian")
    assert not torch.allclose(net.logit(other), net.logit(meas))
    with pytest.raises(ValueError, match="class_index is None"):
        net.logit(MeasurementFeatures.from_detections(det))


def brute_force_proximity(po_xy, po_r, po_cls, meas_xy, meas_cls) -> list[list[float]]:
    """(d_est, d_any, r_any) of each measurement by loops over the POs (legacy_proximity's docstring)."""
    out = []
    for (x, y), c in zip(meas_xy, meas_cls):
        d_est, d_any, r_any = math.inf, math.inf, 0.0
        for (px, py), r, pc in zip(po_xy, po_r, po_cls):
            if pc != c:
                continue
            d = math.hypot(x - px, y - py)
            if r >= PROXIMITY_EXISTENCE:
                d_est = min(d_est, d)
            if d < d_any:
                d_any, r_any = d, r
        if d_any > PROXIMITY_MAX_DISTANCE:
            r_any = 0.0
        out.append([min(d_est, PROXIMITY_MAX_DISTANCE), min(d_any, PROXIMITY_MAX_DISTANCE), r_any])
    return out


@pytest.mark.parametrize("num_po, num_meas", [(6, 9), (0, 3), (4, 0), (1, 1)])
def test_legacy_proximity_matches_brute_force(num_po, num_meas):
    """d_est, d_any, r_any of every measurement against the POs of its class (the clutter network's input)."""
    gen = torch.Generator().manual_seed(num_po + 10 * num_meas)
    po_xy = torch.rand(num_po, 2, generator=gen, dtype=D) * 16.0
    po_r = torch.rand(num_po, generator=gen, dtype=D)
    po_cls = torch.randint(0, 2, (num_po,), generator=gen)
    meas_xy = torch.rand(num_meas, 2, generator=gen, dtype=D) * 16.0
    meas_cls = torch.randint(0, 2, (num_meas,), generator=gen)
    po = PoFeatures(motion=torch.cat([po_xy, torch.randn(num_po, 2, generator=gen, dtype=D)], 1),
                    box=torch.ones(num_po, 3, dtype=D), existence=po_r, class_index=po_cls)
    meas = MeasurementFeatures(motion=torch.cat([meas_xy, torch.zeros(num_meas, 2, dtype=D)], 1),
                               box=torch.ones(num_meas, 3, dtype=D), class_index=meas_cls)
    got = legacy_proximity(po, meas)
    assert got.shape == (num_meas, 3)
    expected = brute_force_proximity(po_xy.tolist(), po_r.tolist(), po_cls.tolist(), meas_xy.tolist(),
                                     meas_cls.tolist())
    torch.testing.assert_close(got, torch.tensor(expected, dtype=D).reshape(num_meas, 3))


def test_data_without_bev_runs_with_a_warning():
    with pytest.warns(UserWarning, match="no BEV feature maps"):
        nets = small(bev=BevInputs(available=False))
    assert nets.encoder is None and nets.affinity.similarities == ("motion", "box", "bp")
    assert nets.false_alarm.inputs == ("box",)
    data = inputs()
    po, meas = features(nets, data, bev=False)
    out = nets(data["beta"], data["xi"], po, meas)
    assert bool(torch.isfinite(out.beta_enh).all())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        small(bev=BevInputs(available=False), encoder=None)  # nothing to warn about


def test_hydra_config_builds_the_networks_and_config_of_gives_it_back():
    """model.networks is a `_partial_` config: instantiate makes the factory the module calls with the run-time
    values; `config_of` turns the factory back into the config (what a checkpoint records)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from nebp_lightning.components import build, config_of

    cfg = {"_target_": "nebp_lightning.nn.nebp_plus.NebpPlusNetworks", "_partial_": True, "encoder": None,
           "affinity": {"_target_": "nebp_lightning.nn.affinity.AffinityNetwork", "_partial_": True,
                        "features": ["motion", "bp"], "similarity_hidden": [8, 8], "weight_hidden": [8],
                        "motion_scale": [1.0, 1.0, 2.0, 2.0]},
           "false_alarm": None}
    factory = instantiate(OmegaConf.create(cfg), _convert_="all")
    nets = factory(bev=BevInputs(), u=0.5)
    assert nets.affinity.motion_scale.tolist() == [1.0, 1.0, 2.0, 2.0] and nets.false_alarm is None
    assert [layer.out_features for layer in nets.affinity.similarity_nets["motion"][::2]] == [8, 8, 1]
    assert config_of(factory) == cfg and config_of(build(cfg)) == cfg
    assert config_of(NebpPlusNetworks)["_target_"] == "nebp_lightning.nn.nebp_plus.NebpPlusNetworks"


def test_missing_features_and_bad_configs_raise_clear_errors():
    nets = small()
    data = inputs()
    po = PoFeatures(motion=data["po_motion"], box=data["po_box"])
    _, meas = features(nets, data)
    with pytest.raises(ValueError, match="PoFeatures.shape is None"):
        nets(data["beta"], data["xi"], po, meas)
    with pytest.raises(ValueError, match=r"beta must have shape \[I, J\+1\] = \[3, 5\]"):
        nets(data["beta"][:, :3], data["xi"], *features(nets, data))
    with pytest.raises(ValueError, match="PoFeatures.box must have shape"):
        PoFeatures(motion=torch.zeros(2, 4), box=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="MeasurementFeatures.score has 3 rows"):
        MeasurementFeatures(motion=torch.zeros(2, 4), box=torch.zeros(2, 3), score=torch.zeros(3))
    with pytest.raises(ValueError, match="Omega would be empty"):
        small(affinity=dict(features=["bp"]))
    with pytest.raises(ValueError, match="affinity.features lists shape, which model.networks.encoder does not"):
        small(encoder=None)
    with pytest.raises(ValueError, match="false_alarm.inputs lists heat, which model.networks.encoder does not"):
        small(encoder=dict(maps=["shape"]), affinity=None)
    with pytest.raises(ValueError, match="motion_scale"):
        AffinityNetwork(motion_scale=(1.0, 0.0, 1.0, 1.0))
    with pytest.raises(KeyError, match="unknown Table II row"):
        NebpPlusNetworks.from_table_row("nebp")


def test_gradients_reach_every_parameter_of_the_full_model():
    torch.manual_seed(0)
    nets = small()
    data = inputs(4, 5, seed=4)
    po, meas = features(nets, data)
    mask = data["beta"][:, 1:] > 0
    out = nets(data["beta"], data["xi"], po, meas, mask)
    gen = torch.Generator().manual_seed(5)
    target_rho = torch.rand(mask.shape, generator=gen) > 0.7
    l_a = affinity_loss(out.f_rho[mask], target_rho[mask])
    l_f = false_alarm_loss(out.f_omega, data["det"].score > 0.5, u=0.5, logit=out.f_omega_logit)
    # A stand-in for the tracking loss on the enhanced messages: mass of the (made-up) true pairs.
    p = normalise_beta(out.beta_enh)[:, 1:]
    loss = l_a.total + l_f.total - (p * target_rho).sum() + out.xi_enh.sum()
    loss.backward()
    names = [name for name, _ in nets.named_parameters()]
    assert any(n.startswith("encoder.shape") for n in names) and any(n.startswith("encoder.heat") for n in names)
    for name, parameter in nets.named_parameters():
        assert parameter.grad is not None, name
        assert bool(torch.isfinite(parameter.grad).all()), name
        assert float(parameter.grad.abs().sum()) > 0, name


def tracker_hook(nets):
    """The enhancement hook of `ClassTracker.step` built from the networks (no BEV maps)."""
    def hook(context):
        po = nets.po_features(context.predicted_estimate[:, :4], context.legacy.birth_box)
        out = nets(context.messages.beta, context.xi, po, nets.measurement_features(context.detections),
                   context.pair_mask)
        return out.beta_enh, out.xi_enh
    return hook


def run_tracker(hook):
    from nebp_lightning.bp.params import ClassParams
    from nebp_lightning.bp.tracker import ClassTracker

    tracker = ClassTracker(ClassParams(num_particles=100), seed=3)
    start = torch.tensor([[0.0, 0.0, 1.0, 0.0], [6.0, 5.0, 0.0, 1.0]], dtype=D)
    for k in range(3):
        tracks = tracker.step(start + 0.5 * k * torch.cat([start[:, 2:], torch.zeros(2, 2, dtype=D)], 1),
                              timestamp=0.5 * k, enhance=hook)
    return tracks


def test_bp_only_networks_in_the_tracker_change_nothing_and_full_networks_run():
    plain = run_tracker(None)
    same = run_tracker(tracker_hook(NebpPlusNetworks.from_table_row("bp")))
    torch.testing.assert_close(same.existence, plain.existence, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(same.state, plain.state, rtol=1e-10, atol=1e-12)
    with pytest.warns(UserWarning, match="no BEV"):
        nets = small(bev=BevInputs(available=False), false_alarm=dict(inputs=["box", "shape", "heat", "score"]))
    enhanced = run_tracker(tracker_hook(nets))
    assert len(enhanced) == len(plain) and bool(torch.isfinite(enhanced.existence).all())
    assert enhanced.existence.requires_grad


def test_l_a_and_l_f_both_train_the_shared_bev_encoder():
    """The paper's one encoder for both networks: L_A gives the BEV encoder gradients (and the affinity network's
    own weights theirs), and so does L_F."""
    data = inputs(4, 5, seed=4)
    mask = data["beta"][:, 1:] > 0
    target_rho = torch.rand(mask.shape, generator=torch.Generator().manual_seed(5)) > 0.7
    torch.manual_seed(0)
    nets = small()
    out = nets(data["beta"], data["xi"], *features(nets, data), mask)
    affinity_loss(out.f_rho[mask], target_rho[mask]).total.backward(retain_graph=True)
    assert sum(float(p.grad.abs().sum()) for p in nets.encoder.parameters() if p.grad is not None) > 0
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in nets.affinity.parameters()
               if p.requires_grad and p.dim() > 1)
    nets.zero_grad()
    false_alarm_loss(out.f_omega, data["det"].score > 0.5, u=0.5, logit=out.f_omega_logit).total.backward()
    assert sum(float(p.grad.abs().sum()) for p in nets.encoder.heat.parameters()) > 0
