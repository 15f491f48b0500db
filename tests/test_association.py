"""association_marginals against exact enumeration of every valid association event."""

import itertools

import pytest
import torch

from nebp_lightning.bp import association_marginals
from nebp_lightning.bp.association import PairMatrix
from nebp_lightning.bp.messages import beta_from_likelihoods, mixture_weights


def brute_force_marginals(beta: torch.Tensor, xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """p(a^i = j) and p(b^j = 0) by summing prod_i beta_i(a^i) prod_{j unassigned} xi_j over all valid a."""
    num_legacy, num_meas = beta.shape[0], beta.shape[1] - 1
    p_legacy = torch.zeros_like(beta)
    p_new = torch.zeros(num_meas, dtype=beta.dtype)
    total = 0.0
    for a in itertools.product(range(num_meas + 1), repeat=num_legacy):
        used = [j for j in a if j > 0]
        if len(used) != len(set(used)):
            continue
        weight = 1.0
        for i, j in enumerate(a):
            weight *= float(beta[i, j])
        for j in range(1, num_meas + 1):
            if j not in used:
                weight *= float(xi[j - 1])
        total += weight
        for i, j in enumerate(a):
            p_legacy[i, j] += weight
        for j in range(1, num_meas + 1):
            if j not in used:
                p_new[j - 1] += weight
    return p_legacy / total, p_new / total


def random_problem(num_legacy: int, num_meas: int, seed: int, sparsity: float = 0.3):
    g = torch.Generator().manual_seed(seed)
    beta = torch.rand(num_legacy, num_meas + 1, generator=g, dtype=torch.float64) * 10.0
    beta[:, 1:] *= torch.rand(num_legacy, num_meas, generator=g, dtype=torch.float64) > sparsity
    beta[:, 0] += 0.05
    xi = 1.0 + torch.rand(num_meas, generator=g, dtype=torch.float64) * 3.0
    return beta, xi


LAYOUTS = ("dense", "pairs")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("num_legacy,num_meas", [(1, 1), (1, 2), (1, 5), (2, 1), (4, 1), (6, 1)])
@pytest.mark.parametrize("seed", range(4))
def test_exact_on_trees(num_legacy, num_meas, seed, layout):
    beta, xi = random_problem(num_legacy, num_meas, seed)
    for iterations in (1, 3):
        p_legacy, p_new = association_marginals(beta, xi, num_iterations=iterations, layout=layout)
        exact_legacy, exact_new = brute_force_marginals(beta, xi)
        torch.testing.assert_close(p_legacy, exact_legacy, atol=1e-6, rtol=0)
        torch.testing.assert_close(p_new, exact_new, atol=1e-6, rtol=0)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("num_legacy,num_meas", [(2, 2), (3, 3), (4, 3), (3, 5)])
@pytest.mark.parametrize("seed", range(5))
def test_close_on_small_loopy_problems(num_legacy, num_meas, seed, layout):
    beta, xi = random_problem(num_legacy, num_meas, seed)
    p_legacy, p_new = association_marginals(beta, xi, num_iterations=200, tolerance=1e-12, layout=layout)
    exact_legacy, exact_new = brute_force_marginals(beta, xi)
    torch.testing.assert_close(p_legacy.sum(1), torch.ones(num_legacy, dtype=torch.float64))
    # Loopy BP is approximate; on these problems its marginals stay within a few hundredths.
    assert (p_legacy - exact_legacy).abs().max() < 0.08
    assert (p_new - exact_new).abs().max() < 0.08


def test_converged_fixed_point_is_the_same_from_more_iterations():
    beta, xi = random_problem(5, 6, seed=11)
    a, _ = association_marginals(beta, xi, num_iterations=100, tolerance=1e-13)
    b, _ = association_marginals(beta, xi, num_iterations=400)
    torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


def test_rows_sum_to_one_and_scale_invariance():
    beta, xi = random_problem(7, 9, seed=3)
    p_legacy, p_new = association_marginals(beta, xi)
    torch.testing.assert_close(p_legacy.sum(1), torch.ones(7, dtype=torch.float64))
    assert ((p_new >= 0) & (p_new <= 1)).all()
    scaled, scaled_new = association_marginals(beta * torch.logspace(-30, 30, 7, dtype=torch.float64)[:, None], xi)
    torch.testing.assert_close(scaled, p_legacy)
    torch.testing.assert_close(scaled_new, p_new)


def test_empty_sides():
    p_legacy, p_new = association_marginals(torch.zeros(0, 4, dtype=torch.float64), torch.full((3,), 2.0))
    assert p_legacy.shape == (0, 4) and torch.equal(p_new, torch.ones(3))
    beta = torch.tensor([[0.3], [2.0]], dtype=torch.float64)
    p_legacy, p_new = association_marginals(beta, torch.zeros(0, dtype=torch.float64))
    assert torch.equal(p_legacy, torch.ones(2, 1, dtype=torch.float64)) and p_new.shape == (0,)


def test_single_legacy_po_single_measurement_closed_form():
    beta = torch.tensor([[0.4, 3.0]], dtype=torch.float64)
    xi = torch.tensor([2.5], dtype=torch.float64)
    p_legacy, p_new = association_marginals(beta, xi, num_iterations=1)
    expected = 3.0 / 2.5 / (0.4 + 3.0 / 2.5)  # nu = 1 / xi exactly
    assert abs(float(p_legacy[0, 1]) - expected) < 1e-12
    assert abs(float(p_new[0]) - (1 - expected)) < 1e-12


def test_gradients_are_finite_and_flow_through_iterations():
    beta, xi = random_problem(4, 5, seed=2, sparsity=0.0)
    beta.requires_grad_(True)
    xi.requires_grad_(True)
    p_legacy, p_new = association_marginals(beta, xi, num_iterations=10)
    (p_legacy[:, 1:].diagonal().sum() + p_new.sum()).backward()
    assert torch.isfinite(beta.grad).all() and torch.isfinite(xi.grad).all()
    assert beta.grad.abs().sum() > 0 and xi.grad.abs().sum() > 0


def test_gradient_matches_finite_differences():
    beta, xi = random_problem(3, 3, seed=5, sparsity=0.0)
    beta.requires_grad_(True)
    xi.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda b, x: association_marginals(b, x, num_iterations=15), (beta, xi), eps=1e-6, atol=1e-5
    )


@pytest.mark.parametrize("layout", LAYOUTS)
def test_zero_rows_from_gating_do_not_produce_nan(layout):
    beta = torch.tensor([[1.0, 0.0, 0.0], [0.2, 5.0, 0.0]], dtype=torch.float64)
    xi = torch.tensor([1.5, 4.0], dtype=torch.float64)
    p_legacy, p_new = association_marginals(beta, xi, layout=layout)
    assert torch.isfinite(p_legacy).all() and torch.isfinite(p_new).all()
    assert float(p_legacy[0, 0]) == 1.0 and float(p_new[1]) == 1.0


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="xi must be"):
        association_marginals(torch.ones(2, 3), torch.ones(3))
    with pytest.raises(ValueError, match="num_iterations"):
        association_marginals(torch.ones(2, 3), torch.ones(2), num_iterations=0)


def gated_problem(num_objects: int, seed: int):
    """A frame of num_objects POs and as many measurements on a line, each PO gated with its few neighbours
    (beta = 0 beyond 2 places), as the gate leaves it at hundreds of objects."""
    g = torch.Generator().manual_seed(seed)
    beta = torch.rand(num_objects, num_objects + 1, generator=g, dtype=torch.float64) * 5.0
    far = (torch.arange(num_objects)[:, None] - torch.arange(num_objects)[None, :]).abs() > 2
    beta[:, 1:][far] = 0.0
    xi = 1.0 + torch.rand(num_objects, generator=g, dtype=torch.float64)
    return beta, xi


def test_the_pair_layout_equals_the_dense_one_with_its_gradients():
    beta, xi = gated_problem(300, seed=4)  # 90,000 entries, 1,494 pairs: "auto" takes the pairs
    results = {}
    for layout in ("dense", "pairs", "auto"):
        b, x = beta.clone().requires_grad_(True), xi.clone().requires_grad_(True)
        p_legacy, p_new = association_marginals(b, x, num_iterations=30, layout=layout)
        (p_legacy[:, 1:].diagonal().sum() + (p_new * torch.linspace(0, 1, len(p_new))).sum()).backward()
        results[layout] = (p_legacy, p_new, b.grad * (beta > 0), x.grad)
    for got, want in zip(results["pairs"], results["dense"]):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-9)
    for got, want in zip(results["auto"], results["pairs"]):
        assert torch.equal(got, want)


def test_the_pair_layout_without_pairs():
    beta = torch.cat([torch.rand(4, 1, dtype=torch.float64) + 0.1, torch.zeros(4, 3, dtype=torch.float64)], 1)
    p_legacy, p_new = association_marginals(beta, torch.full((3,), 2.0, dtype=torch.float64), layout="pairs")
    assert torch.equal(p_legacy[:, 0], torch.ones(4, dtype=torch.float64)) and not p_legacy[:, 1:].any()
    assert torch.equal(p_new, torch.ones(3, dtype=torch.float64))


def test_an_unknown_layout_is_refused():
    with pytest.raises(ValueError, match="layout must be 'auto', 'dense' or 'pairs', got 'sparse'"):
        association_marginals(torch.ones(2, 3), torch.ones(2), layout="sparse")


def pair_matrix(beta: torch.Tensor) -> PairMatrix:
    pair = torch.nonzero(beta[:, 1:] > 0)
    return PairMatrix(beta[:, 0], beta[:, 1:][pair[:, 0], pair[:, 1]], pair, beta.shape[1] - 1)


def test_beta_held_as_a_pair_matrix_gives_the_marginals_of_the_dense_one():
    """beta as column 0 and its pairs (`PairMatrix`, what a large frame holds) in, p_legacy as one out: the
    marginals and their gradients of the dense matrix."""
    beta, xi = gated_problem(300, seed=5)
    b = beta.clone().requires_grad_(True)
    p_dense, p_new_dense = association_marginals(b, xi, num_iterations=30, layout="dense")
    (p_dense[:, 0] * torch.linspace(0, 1, 300, dtype=torch.float64)).sum().backward()
    held = pair_matrix(beta)
    first = held.first.clone().requires_grad_(True)
    p_pairs, p_new = association_marginals(PairMatrix(first, held.pairs, held.pair_index, 300), xi, num_iterations=30)
    (p_pairs.first * torch.linspace(0, 1, 300, dtype=torch.float64)).sum().backward()
    assert isinstance(p_pairs, PairMatrix) and p_pairs.shape == (300, 301)
    torch.testing.assert_close(p_pairs.dense(), p_dense, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(p_new, p_new_dense, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(first.grad, b.grad[:, 0], atol=1e-12, rtol=1e-9)
    empty, p_new = association_marginals(PairMatrix(held.first, held.pairs[:0], held.pair_index[:0], 0), xi[:0])
    assert torch.equal(empty.first, torch.ones(300, dtype=torch.float64)) and len(p_new) == 0


def test_pair_matrix_argmax_and_row_sums_are_the_dense_ones_with_ties():
    beta, _ = gated_problem(60, seed=6)
    beta = (beta * 2).round() / 2  # ties within rows and with column 0
    beta[3, 1:] = 0.0  # a row without pairs
    beta[4, 0] = beta[4, 1:].max()  # column 0 ties with the best pair: 0 wins
    held = pair_matrix(beta)
    assert torch.equal(held.argmax(), beta.argmax(1))
    assert torch.equal(held.dense(), beta)
    torch.testing.assert_close(held.per_po(held.pairs), beta[:, 1:].sum(1), atol=1e-12, rtol=0)


def test_beta_from_likelihoods_in_pairs_is_the_dense_softmax():
    generator = torch.Generator().manual_seed(7)
    num_legacy, num_meas = 200, 150
    pair = torch.nonzero(torch.rand(num_legacy, num_meas, generator=generator) < 0.02)
    existence = torch.rand(num_legacy, generator=generator, dtype=torch.float64)
    existence[:5] = 0.0  # rows of r = 0: column 0 alone
    log_l = torch.randn(len(pair), generator=generator, dtype=torch.float64) * 30  # up to exp(+-100)
    p_d = torch.rand(num_legacy, generator=generator, dtype=torch.float64)
    dense, share = beta_from_likelihoods(existence, log_l, pair, num_legacy, num_meas, p_d, layout="dense")
    held, share_pairs = beta_from_likelihoods(existence, log_l, pair, num_legacy, num_meas, p_d)  # auto: pairs
    assert isinstance(held, PairMatrix) and torch.equal(share, share_pairs)
    torch.testing.assert_close(held.dense(), dense, atol=1e-14, rtol=1e-12)
    weights_dense = mixture_weights(dense, pair, share)
    for got, want in zip(mixture_weights(held, pair, share), weights_dense):
        torch.testing.assert_close(got, want, atol=1e-14, rtol=1e-12)
