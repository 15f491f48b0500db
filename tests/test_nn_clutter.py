"""The local clutter intensity (nn/clutter.py): L_C's optimum is the density ratio, the reference points are BP's
clutter density, and NEBP+ scales each measurement's messages by the network's m = f_FA / p_FA."""

import math
from functools import partial

import pytest
import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.nn import FalseAlarmNetwork, MeasurementFeatures, NebpPlusNetworks, PoFeatures
from nebp_lightning.nn.clutter import ClutterNetwork, reference_points
from nebp_lightning.nn.losses import clutter_loss
from nebp_lightning.nn.enhancement import enhance_messages
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.features import (CROSS_WIDTH, PROXIMITY_EXISTENCE, PROXIMITY_MAX_DISTANCE,
                                         legacy_cross_proximity, legacy_proximity, point_cross_proximity,
                                         point_proximity)

D = torch.float64


def test_l_c_drives_the_logit_to_the_log_density_ratio():
    """Trained on points whose distance to an established PO has density p_FA(d) = 2 (1 - d / 10) / 10 against
    reference points with d uniform on [0, 10] (p_ref = 1 / 10), the logit converges to log p_FA / p_ref =
    log 2 (1 - d / 10), whatever the two sample sizes (each term of L_C is normalised by its count)."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    d_fa = 10.0 * (1.0 - torch.sqrt(torch.rand(20000, generator=gen, dtype=D)))  # density 2 (1 - d / 10) / 10
    d_ref = 10.0 * torch.rand(5000, generator=gen, dtype=D)
    as_proximity = lambda d: torch.stack([d, d, torch.full_like(d, 0.9)], 1)  # noqa: E731
    car = TRACKING_CLASSES.index("car")
    net = ClutterNetwork(hidden=(16, 16)).double()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(400):
        optimizer.zero_grad()
        loss = clutter_loss(net.logit(as_proximity(d_fa), torch.full((20000,), car)),
                            net.logit(as_proximity(d_ref), torch.full((5000,), car)))
        loss.backward()
        optimizer.step()
    d = torch.tensor([0.5, 2.0, 4.0, 6.0], dtype=D)
    expected = torch.log(2.0 * (1.0 - d / 10.0))
    got = net.logit(as_proximity(d), torch.full((4,), car)).detach()
    torch.testing.assert_close(got, expected, atol=0.12, rtol=0)
    m = net.weight(as_proximity(d), torch.full((4,), car))
    torch.testing.assert_close(m, torch.exp(-got), rtol=1e-12, atol=0)


def test_clutter_loss_by_hand_and_without_false_alarms():
    fa, ref = torch.tensor([0.0, 2.0], dtype=D), torch.tensor([-1.0], dtype=D)
    expected = -(math.log(0.5) + math.log(1 / (1 + math.exp(-2.0)))) / 2 - math.log(1 - 1 / (1 + math.exp(1.0)))
    torch.testing.assert_close(clutter_loss(fa, ref), torch.tensor(expected, dtype=D))
    torch.testing.assert_close(clutter_loss(fa[:0], ref), torch.tensor(-math.log(1 - 1 / (1 + math.exp(1.0))),
                                                                      dtype=D))


def test_reference_points_are_uniform_on_the_roi_square_and_need_the_ego_position():
    points = reference_points((100.0, -50.0), 54.0, 20000, D, generator=torch.Generator().manual_seed(0))
    assert points.shape == (20000, 2) and points.dtype == D
    assert bool(((points - points.new_tensor([100.0, -50.0])).abs() <= 54.0).all())
    # uniform on [-54, 54]: mean 0 and variance 54^2 / 3 per axis
    centred = points - points.new_tensor([100.0, -50.0])
    torch.testing.assert_close(centred.mean(0), torch.zeros(2, dtype=D), atol=1.5, rtol=0)
    torch.testing.assert_close(centred.var(0), torch.full((2,), 54.0 ** 2 / 3, dtype=D), rtol=0.03, atol=0)
    with pytest.raises(ValueError, match="Frame.ego_xy"):
        reference_points(None, 54.0, 10)


def test_point_proximity_is_legacy_proximity_of_the_points():
    gen = torch.Generator().manual_seed(3)
    po_xy, r = 20 * torch.rand(5, 2, generator=gen, dtype=D), torch.rand(5, generator=gen, dtype=D)
    z = 20 * torch.rand(7, 2, generator=gen, dtype=D)
    po = PoFeatures(motion=torch.cat([po_xy, torch.zeros(5, 2, dtype=D)], 1), box=torch.ones(5, 3, dtype=D),
                    existence=r)
    meas = MeasurementFeatures(motion=torch.cat([z, torch.zeros(7, 2, dtype=D)], 1), box=torch.ones(7, 3, dtype=D))
    torch.testing.assert_close(point_proximity(z, po_xy, r), legacy_proximity(po, meas), rtol=0, atol=0)
    assert point_proximity(z, po_xy[:0], r[:0]).tolist() == [[PROXIMITY_MAX_DISTANCE] * 2 + [0.0]] * 7


@pytest.mark.parametrize("use_false_alarm", [False, True])
def test_nebp_plus_scales_both_sides_of_each_measurement_by_the_clutter_weight(use_false_alarm):
    """The clutter network: beta_enh_i(j) = w_j m_j beta_hat_i(j) (+ relu f_rho) and xi_enh = 1 + w_j m_j (xi - 1),
    with w the false-alarm coefficient (1 without it) and m = exp(-D_Clu) on the measurement's proximity; m is
    detached (L_C alone trains D_Clu)."""
    torch.manual_seed(0)
    nets = NebpPlusNetworks(encoder=None, affinity=None,
                            false_alarm=partial(FalseAlarmNetwork, inputs=["box"], hidden=(8,)) if use_false_alarm
                            else None, clutter=partial(ClutterNetwork, hidden=(8,))).double()
    torch.nn.init.normal_(nets.clutter.net[-1].weight, std=1.0)  # away from the start's m = 1
    gen = torch.Generator().manual_seed(0)
    beta = torch.rand(3, 5, generator=gen, dtype=D)
    xi = 1 + 3 * torch.rand(4, generator=gen, dtype=D)
    det = ClassDetections(z=torch.tensor([[0.5, 0, 0, 0], [3.0, 0, 0, 0], [8.0, 0, 0, 0], [30.0, 0, 0, 0]], dtype=D),
                          size=torch.ones(4, 3, dtype=D), height=torch.zeros(4), yaw=torch.zeros(4),
                          score=torch.rand(4, dtype=D, generator=gen))
    po = PoFeatures(motion=torch.zeros(3, 4, dtype=D), box=torch.ones(3, 3, dtype=D),
                    existence=torch.tensor([0.9, 0.2, 0.6], dtype=D))
    meas = nets.measurement_features(det, class_name="truck")
    out = nets(beta, xi, po, meas)
    y = legacy_proximity(po, meas)
    m = torch.exp(-nets.clutter.logit(y, meas.class_index)).detach()
    assert not torch.allclose(m, torch.ones_like(m))
    w = out.f_omega if use_false_alarm else torch.ones(4, dtype=D)
    expected = enhance_messages(beta, xi, torch.zeros(3, 4, dtype=D), w * m, beta[:, 1:] > 0)
    torch.testing.assert_close(out.beta_enh, expected[0])
    torch.testing.assert_close(out.xi_enh, expected[1])
    total = out.beta_enh.sum() + out.xi_enh.sum()
    assert total.requires_grad == use_false_alarm  # D_Far's f_omega carries gradients, m does not
    if use_false_alarm:
        total.backward()
    assert all(p.grad is None for p in nets.clutter.parameters())
    with pytest.raises(ValueError, match="class index"):
        nets(beta, xi, po, MeasurementFeatures(motion=det.z, box=det.size))


def test_the_clutter_network_checks_the_width_of_its_input():
    car = torch.full((2,), TRACKING_CLASSES.index("car"))
    assert ClutterNetwork(hidden=(4,)).double().logit(torch.ones(2, 3, dtype=D), car).shape == (2,)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        ClutterNetwork(hidden=(4,)).double().logit(torch.ones(2, 4, dtype=D), car)
    with pytest.raises(ValueError, match=rf"\[N, {3 + CROSS_WIDTH}\]"):
        ClutterNetwork(hidden=(4,), cross=True).double().logit(torch.ones(2, 3, dtype=D), car)
    with pytest.raises(ConfigError, match="model.networks.clutter.lr must be positive"):
        ClutterNetwork(lr=0.0)


def _cross_by_loops(z, z_class, po_xy, existence, po_class):
    """(d_cross, one-hot class) by enumeration: the nearest established PO of another class within the cap."""
    out = torch.zeros(len(z), CROSS_WIDTH, dtype=z.dtype)
    for n in range(len(z)):
        best, best_class = PROXIMITY_MAX_DISTANCE, None
        for i in range(len(po_xy)):
            d = float((z[n] - po_xy[i]).norm())
            if int(po_class[i]) != int(z_class[n]) and existence[i] >= PROXIMITY_EXISTENCE and d <= best:
                best, best_class = d, int(po_class[i])
        out[n, 0] = best
        if best_class is not None:
            out[n, 1 + best_class] = 1.0
    return out


def test_point_cross_proximity_agrees_with_enumeration_and_ignores_the_points_own_class():
    gen = torch.Generator().manual_seed(8)
    po_xy, r = 24 * torch.rand(9, 2, generator=gen, dtype=D), torch.rand(9, generator=gen, dtype=D)
    po_class = torch.randint(0, len(TRACKING_CLASSES), (9,), generator=gen)
    z = 24 * torch.rand(11, 2, generator=gen, dtype=D)
    z_class = torch.randint(0, len(TRACKING_CLASSES), (11,), generator=gen)
    got = point_cross_proximity(z, z_class, po_xy, r, po_class)
    torch.testing.assert_close(got, _cross_by_loops(z, z_class, po_xy, r, po_class), rtol=0, atol=1e-12)
    assert got.dtype == D and bool((got[:, 1:].sum(1) <= 1).all())
    # a truck box on an established car PO: 0.3 m and the car's class; the truck PO beside it does not count
    car, truck = TRACKING_CLASSES.index("car"), TRACKING_CLASSES.index("truck")
    box = torch.tensor([[0.0, 0.0]], dtype=D)
    pos = torch.tensor([[0.3, 0.0], [0.1, 0.0]], dtype=D)
    y = point_cross_proximity(box, torch.tensor([truck]), pos, torch.tensor([0.9, 0.9], dtype=D),
                              torch.tensor([car, truck]))
    assert y[0, 0].item() == pytest.approx(0.3) and y[0, 1:].nonzero().flatten().tolist() == [car]
    # an unestablished car PO, or none at all: the cap and no class
    none = [[PROXIMITY_MAX_DISTANCE] + [0.0] * (CROSS_WIDTH - 1)]
    assert point_cross_proximity(box, torch.tensor([truck]), pos, torch.tensor([0.2, 0.9], dtype=D),
                                 torch.tensor([car, truck])).tolist() == none
    assert point_cross_proximity(box, torch.tensor([truck]), pos[:0], r[:0], po_class[:0]).tolist() == none


def test_nebp_plus_feeds_the_cross_class_proximity_to_the_clutter_network_and_needs_the_classes():
    """The clutter network with cross=true: D_Clu reads (d_est, d_any, r_any, d_cross, class of that PO) of each
    measurement against the POs of the step of all classes (class_index on both sides); without the classes it says
    what it needs."""
    torch.manual_seed(0)
    nets = NebpPlusNetworks(encoder=None, affinity=None, false_alarm=None,
                            clutter=partial(ClutterNetwork, hidden=(8,), cross=True)).double()
    assert nets.clutter.net[0].in_features == 3 + CROSS_WIDTH + len(TRACKING_CLASSES)
    torch.nn.init.normal_(nets.clutter.net[-1].weight, std=1.0)
    gen = torch.Generator().manual_seed(2)
    car, truck = TRACKING_CLASSES.index("car"), TRACKING_CLASSES.index("truck")
    beta, xi = torch.rand(3, 4, generator=gen, dtype=D), 1 + torch.rand(3, generator=gen, dtype=D)
    po = PoFeatures(motion=torch.tensor([[0.0, 0, 0, 0], [5.0, 0, 0, 0], [20.0, 0, 0, 0]], dtype=D),
                    box=torch.ones(3, 3, dtype=D), existence=torch.tensor([0.9, 0.8, 0.7], dtype=D),
                    class_index=torch.tensor([car, truck, truck]))
    meas = MeasurementFeatures(motion=torch.tensor([[0.2, 0, 0, 0], [5.5, 0, 0, 0], [19.0, 0, 0, 0]], dtype=D),
                               box=torch.ones(3, 3, dtype=D), class_index=torch.tensor([truck, truck, car]))
    pair_mask = po.class_index[:, None] == meas.class_index[None]
    beta[:, 1:] = torch.where(pair_mask, beta[:, 1:], torch.zeros_like(beta[:, 1:]))
    out = nets(beta, xi, po, meas, pair_mask)
    y = torch.cat([legacy_proximity(po, meas), legacy_cross_proximity(po, meas)], dim=1)
    assert y[:, 3].tolist() == pytest.approx([0.2, 5.5, 1.0])  # the car PO, the car PO, the truck PO at 20 m
    m = torch.exp(-nets.clutter.logit(y, meas.class_index)).detach()
    expected = enhance_messages(beta, xi, torch.zeros(3, 3, dtype=D), m, pair_mask)
    torch.testing.assert_close(out.beta_enh, expected[0])
    torch.testing.assert_close(out.xi_enh, expected[1])
    with pytest.raises(ValueError, match="class_index of both"):
        nets(beta, xi, PoFeatures(motion=po.motion, box=po.box, existence=po.existence), meas, pair_mask)
