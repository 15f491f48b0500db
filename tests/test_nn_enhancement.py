"""Message enhancement (paper Sec. III-C) against hand computations and brute-force association marginals."""

import itertools
import math

import pytest
import torch

from nebp_lightning.bp import association_marginals
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.nn import NebpPlusNetworks, PoFeatures, enhance_messages, enhancement_factor, normalise_beta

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
