"""Message enhancement (paper Sec. III-C) against hand computations and brute-force association marginals."""

import itertools
import math
from functools import partial

import pytest
import torch

from nebp_lightning.bp import association_marginals
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.nn import (FalseAlarmNetwork, NebpPlusNetworks, PoFeatures, enhance_messages, enhancement_factor,
                               normalise_beta)
from nebp_lightning.nn.enhancement import false_alarm_likelihood_ratio
from nebp_lightning.nn.losses import false_alarm_loss

D = torch.float64
BETA = torch.tensor([[0.2, 0.6, 0.2, 0.0], [1.0, 0.5, 0.0, 0.5]], dtype=D)
XI = torch.tensor([1.0, 3.0, 11.0], dtype=D)
F_RHO = torch.tensor([[1.0, -2.0, 3.0], [0.0, 0.4, 0.2]], dtype=D)
F_OMEGA = torch.tensor([0.5, 0.8, 0.1], dtype=D)
MASK = torch.tensor([[True, True, False], [True, False, True]])


def brute_force_marginals(beta, xi):
    """Exact p(a^i = j) and p(b^j = 0) by enumerating every joint association event."""
    num_po, num_meas = beta.shape[0], beta.shape[1] - 1
    p_legacy, p_new, total = torch.zeros_like(beta), torch.zeros(num_meas, dtype=beta.dtype), 0.0
    for event in itertools.product(range(num_meas + 1), repeat=num_po):
        used = [a for a in event if a > 0]
        if len(used) != len(set(used)):
            continue
        weight = math.prod(float(beta[i, a]) for i, a in enumerate(event))
        weight *= math.prod(float(xi[j]) for j in range(num_meas) if j + 1 not in used)
        total += weight
        for i, a in enumerate(event):
            p_legacy[i, a] += weight
        for j in range(num_meas):
            if j + 1 not in used:
                p_new[j] += weight
    return p_legacy / total, p_new / total


def test_enhanced_messages_match_hand_computation():
    beta_enh, xi_enh = enhance_messages(BETA, XI, F_RHO, F_OMEGA, MASK)
    # beta_hat rows: [0.2, 0.6, 0.2, 0] and [0.5, 0.25, 0, 0.25]; f_rho at masked-out pairs is ignored.
    expected = torch.tensor([[0.2, 0.5 * 0.6 + 1.0, 0.8 * 0.2, 0.0],
                             [0.5, 0.5 * 0.25, 0.0, 0.1 * 0.25 + 0.2]], dtype=D)
    torch.testing.assert_close(beta_enh, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(xi_enh, torch.tensor([1.0, 1 + 0.8 * 2.0, 1 + 0.1 * 10.0], dtype=D), rtol=0,
                               atol=1e-15)


def test_enhancement_factor_matches_paper_formula():
    c = enhancement_factor(BETA, F_RHO, F_OMEGA, MASK)
    expected = torch.tensor([[0.5 + 1.0 / 0.6, 0.8, 0.1], [0.5, 0.8, 0.1 + 0.2 / 0.25]], dtype=D)
    torch.testing.assert_close(c, expected, rtol=0, atol=1e-12)
    beta_enh, _ = enhance_messages(BETA, XI, F_RHO, F_OMEGA, MASK)
    torch.testing.assert_close(beta_enh[:, 1:], c * normalise_beta(BETA)[:, 1:], rtol=0, atol=1e-15)
    # A positive relu(f_rho) on a pair with beta_hat = 0 inside the gate needs an infinite factor.
    assert math.isinf(enhancement_factor(BETA, F_RHO, F_OMEGA)[0, 2])


def test_neutral_coefficients_keep_the_association_marginals():
    beta_enh, xi_enh = enhance_messages(BETA, XI, torch.zeros(2, 3, dtype=D), torch.ones(3, dtype=D), MASK)
    assert torch.equal(xi_enh, XI)
    for got, want in zip(brute_force_marginals(beta_enh, xi_enh), brute_force_marginals(BETA, XI)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-14)


def test_bp_only_networks_keep_the_association_marginals():
    nets = NebpPlusNetworks.from_table_row("bp")
    assert list(nets.parameters()) == []
    gen = torch.Generator().manual_seed(0)
    beta = torch.rand(3, 4, dtype=D, generator=gen) * torch.tensor([1.0, 10.0, 0.01, 1e3], dtype=D)
    xi = 1 + 5 * torch.rand(3, dtype=D, generator=gen)
    po = PoFeatures(motion=torch.zeros(3, 4, dtype=D), box=torch.ones(3, 3, dtype=D))
    det = ClassDetections(z=torch.zeros(3, 4, dtype=D), size=torch.ones(3, 3, dtype=D), height=torch.zeros(3),
                          yaw=torch.zeros(3), score=torch.ones(3))
    beta_enh, xi_enh, f_rho, f_omega = nets.enhance(beta, xi, po, nets.measurement_features(det))
    assert torch.equal(f_rho, torch.zeros(3, 3, dtype=D)) and torch.equal(f_omega, torch.ones(3, dtype=D))
    assert torch.equal(xi_enh, xi)
    for got, want in zip(brute_force_marginals(beta_enh, xi_enh), brute_force_marginals(beta, xi)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-14)


def test_brute_force_reference_agrees_with_the_tracker_on_a_tree():
    # One legacy PO: the association graph is a tree and the tracker's BP is exact.
    beta_enh, xi_enh = enhance_messages(BETA[1:], XI, F_RHO[1:], F_OMEGA, MASK[1:])
    for got, want in zip(association_marginals(beta_enh, xi_enh), brute_force_marginals(beta_enh, xi_enh)):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_neutral_coefficients_keep_the_tracker_marginals():
    gen = torch.Generator().manual_seed(1)
    beta = torch.rand(5, 7, dtype=D, generator=gen) * (torch.rand(5, 7, dtype=D, generator=gen) > 0.4)
    beta[:, 0] += 0.1
    xi = 1 + 10 * torch.rand(6, dtype=D, generator=gen)
    beta_enh, xi_enh = enhance_messages(beta, xi, torch.randn(5, 6, dtype=D, generator=gen).clamp_max(0),
                                        torch.ones(6, dtype=D))
    for got, want in zip(association_marginals(beta_enh, xi_enh), association_marginals(beta, xi)):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_small_false_alarm_coefficient_makes_the_measurement_clutter():
    f_omega = torch.tensor([1.0, 1e-9, 1.0], dtype=D)
    beta_enh, xi_enh = enhance_messages(BETA, XI, torch.zeros(2, 3, dtype=D), f_omega)
    p_legacy, p_new = brute_force_marginals(beta_enh, xi_enh)
    assert float(p_legacy[:, 2].max()) < 1e-8  # nobody takes measurement 2 (column 2 = j index 1)
    assert float(p_new[1]) > 1 - 1e-8
    assert float(xi_enh[1]) == pytest.approx(1.0, abs=1e-8)  # and it carries no new-object evidence


@pytest.mark.parametrize("num_po, num_meas", [(0, 3), (2, 0), (0, 0)])
def test_empty_inputs_give_empty_finite_outputs(num_po, num_meas):
    beta = torch.rand(num_po, num_meas + 1, dtype=D)
    beta_enh, xi_enh = enhance_messages(beta, torch.ones(num_meas, dtype=D), torch.zeros(num_po, num_meas, dtype=D),
                                        torch.full((num_meas,), 0.5, dtype=D))
    assert beta_enh.shape == (num_po, num_meas + 1) and xi_enh.shape == (num_meas,)
    assert bool(torch.isfinite(beta_enh).all())
    if num_po:
        torch.testing.assert_close(beta_enh[:, 0], torch.ones(num_po, dtype=D))


def test_zero_beta_row_gives_no_nan_and_gradients_are_finite():
    beta = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.7]], dtype=D, requires_grad=True)
    f_rho = torch.tensor([[0.5, -0.5], [2.0, 0.1]], dtype=D, requires_grad=True)
    f_omega = torch.tensor([0.3, 0.9], dtype=D, requires_grad=True)
    xi = torch.tensor([2.0, 4.0], dtype=D, requires_grad=True)
    beta_enh, xi_enh = enhance_messages(beta, xi, f_rho, f_omega, beta.detach()[:, 1:] > 0)
    torch.testing.assert_close(beta_enh.detach(), torch.tensor([[0, 0, 0], [0.3, 0, 0.9 * 0.7 + 0.1]], dtype=D))
    (beta_enh.sum() + xi_enh.sum()).backward()
    for tensor in (beta, f_rho, f_omega, xi):
        assert bool(torch.isfinite(tensor.grad).all())
    # d xi_enh / d f_omega = xi - 1; d beta_enh[1, 2] / d f_omega[1] = beta_hat = 0.7.
    torch.testing.assert_close(f_omega.grad, torch.tensor([0.0 + 1.0, 0.7 + 3.0], dtype=D))
    torch.testing.assert_close(f_rho.grad, torch.tensor([[0.0, 0.0], [0.0, 1.0]], dtype=D))


@pytest.mark.parametrize("field, kwargs", [
    ("xi", dict(xi=torch.ones(2, dtype=D))),
    ("f_rho", dict(f_rho=torch.zeros(3, 2, dtype=D))),
    ("f_omega", dict(f_omega=torch.ones(4, dtype=D))),
    ("pair_mask", dict(pair_mask=torch.ones(2, 3))),
])
def test_shape_errors_name_the_argument(field, kwargs):
    args = dict(beta=BETA, xi=XI, f_rho=F_RHO, f_omega=F_OMEGA, pair_mask=MASK) | kwargs
    with pytest.raises(ValueError, match=field):
        enhance_messages(**args)


def test_false_alarm_loss_optimum_is_the_feature_likelihood_ratio():
    # Two feature values y with n1 true detections and n0 false alarms each: the logits minimising L_F
    # (eqs. L_F1, L_F2) give u f / (1 - f) = p_1(y) / p_0(y), the class-conditional likelihood ratio.
    n1, n0, u = torch.tensor([30.0, 10.0], dtype=D), torch.tensor([5.0, 55.0], dtype=D), 0.5
    logit = torch.zeros(2, dtype=D, requires_grad=True)
    opt = torch.optim.LBFGS([logit], lr=1.0, max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure():
        opt.zero_grad()
        logits = torch.cat([logit.repeat_interleave(n1.long()), logit.repeat_interleave(n0.long())])
        target = torch.cat([torch.ones(int(n1.sum()), dtype=D), torch.zeros(int(n0.sum()), dtype=D)])
        loss = false_alarm_loss(torch.sigmoid(logits), target, u, logit=logits).total
        loss.backward()
        return loss

    opt.step(closure)
    ratio = false_alarm_likelihood_ratio(logit.detach(), u)
    torch.testing.assert_close(ratio, (n1 / n1.sum()) / (n0 / n0.sum()), rtol=1e-6, atol=0)


@pytest.mark.parametrize("p1, p0", [(0.9, 0.1), (0.2, 0.6), (0.5, 0.5)])
def test_likelihood_ratio_form_is_bayes_rule_for_the_features(p1, p0):
    # One measurement, no legacy PO: BP's new-object odds are C = xi - 1. D_Far at the L_F optimum for feature
    # densities p1 (objects) and p0 (false alarms) outputs f = p1 / (p1 + u p0); with the likelihood-ratio
    # form the new PO's existence p(b=0)(xi_enh - 1)/xi_enh must be the posterior C p1 / (C p1 + p0).
    u, c = 0.5, 3.0
    nets = NebpPlusNetworks(encoder=None, affinity=None, u=u,
                            false_alarm=partial(FalseAlarmNetwork, inputs=["box"], form="likelihood_ratio")).double()
    last = [m for m in nets.false_alarm.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.constant_(last.bias, math.log(p1 / (u * p0)))  # logit of f = p1 / (p1 + u p0)
    det = ClassDetections(z=torch.zeros(1, 4, dtype=D), size=torch.ones(1, 3, dtype=D), height=torch.zeros(1),
                          yaw=torch.zeros(1), score=torch.ones(1))
    po = PoFeatures(motion=torch.zeros(0, 4, dtype=D), box=torch.zeros(0, 3, dtype=D))
    out = nets(torch.zeros(0, 2, dtype=D), torch.tensor([1.0 + c], dtype=D), po, nets.measurement_features(det))
    assert float(out.f_omega.detach()) == pytest.approx(p1 / (p1 + u * p0), rel=1e-12)  # the losses still see f_omega
    _, p_new = association_marginals(torch.zeros(0, 2, dtype=D), out.xi_enh)
    existence = float((p_new * (out.xi_enh - 1) / out.xi_enh).detach())
    assert existence == pytest.approx(c * p1 / (c * p1 + p0), rel=1e-12)


def test_likelihood_ratio_form_scales_the_legacy_messages_and_checks_u():
    logit = torch.tensor([2.0, -1.0, 0.0], dtype=D)
    ratio = false_alarm_likelihood_ratio(logit, 0.25)
    torch.testing.assert_close(ratio, 0.25 * torch.sigmoid(logit) / (1 - torch.sigmoid(logit)), rtol=1e-12, atol=0)
    beta_enh, xi_enh = enhance_messages(BETA, XI, torch.zeros(2, 3, dtype=D), ratio, MASK)
    torch.testing.assert_close(beta_enh[:, 1:], ratio * normalise_beta(BETA)[:, 1:], rtol=1e-12, atol=0)
    torch.testing.assert_close(xi_enh, 1 + ratio * (XI - 1), rtol=1e-12, atol=0)
    assert float(false_alarm_likelihood_ratio(torch.tensor([1e6], dtype=D), 1.0)) == pytest.approx(math.exp(20.0))
    with pytest.raises(ValueError, match="u in"):
        false_alarm_likelihood_ratio(logit, 0.0)
    with pytest.raises(ValueError, match="false_alarm.form"):
        FalseAlarmNetwork(form="odds")
    with pytest.raises(ValueError, match="model.loss.u"):
        NebpPlusNetworks(false_alarm=partial(FalseAlarmNetwork, form="likelihood_ratio"), u=0.0)


def test_a_new_likelihood_ratio_model_starts_as_plain_bp():
    from nebp_lightning.lit.module import NebpPlusModule

    networks = partial(NebpPlusNetworks, encoder=None, affinity=None,
                       false_alarm=partial(FalseAlarmNetwork, inputs=["box"], form="likelihood_ratio"))
    module = NebpPlusModule(networks=networks, tracker={"params": {}, "backend": "gaussian"}, loss={"u": 0.25},
                            bev_available=False)
    torch.nn.init.zeros_([m for m in module.networks.false_alarm.net.modules()
                          if isinstance(m, torch.nn.Linear)][-1].weight)
    det = ClassDetections(z=torch.zeros(3, 4, dtype=D), size=torch.ones(3, 3, dtype=D), height=torch.zeros(3),
                          yaw=torch.zeros(3), score=torch.ones(3))
    po = PoFeatures(motion=torch.zeros(2, 4, dtype=D), box=torch.ones(2, 3, dtype=D))
    with torch.no_grad():
        out = module.networks(BETA, XI, po, module.networks.measurement_features(det), MASK)
    torch.testing.assert_close(out.xi_enh, XI, rtol=1e-6, atol=0)  # LR = u e^bias = 1
    torch.testing.assert_close(out.beta_enh, normalise_beta(BETA), rtol=1e-6, atol=0)
