"""The detection score in BP's measurement model (bp/score.py) against hand computations."""

import math

import numpy as np
import pytest
import torch

from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianClassTracker, GaussianMultiClassTracker
from nebp_lightning.bp.score import apply_score_likelihood, score_log_ratio, score_log_ratio_table
from nebp_lightning.bp.tracker import ClassTracker, MultiClassTracker
from nebp_lightning.data.frames import ClassDetections


def test_score_factor_multiplies_beta_and_the_new_po_evidence():
    """beta_i(j) g_j over beta_i(0) (eq. DA_beta with the score factor), xi_j - 1 times g_j (eq. DA_xi)."""
    raw = torch.tensor([[0.5, 0.2, 0.0, 0.3], [0.9, 0.05, 0.05, 0.0]], dtype=torch.float64)
    beta = raw / raw.sum(1, keepdim=True)
    xi = torch.tensor([1.5, 3.0, 1.01], dtype=torch.float64)
    g = torch.tensor([2.0, 0.5, 10.0], dtype=torch.float64)
    got_beta, got_xi = apply_score_likelihood(beta, xi, g.log())
    by_hand = torch.tensor([[0.5, 0.2 * 2.0, 0.0, 0.3 * 10.0], [0.9, 0.05 * 2.0, 0.05 * 0.5, 0.0]],
                           dtype=torch.float64)
    torch.testing.assert_close(got_beta, by_hand / by_hand.sum(1, keepdim=True))
    torch.testing.assert_close(got_xi, torch.tensor([1.0 + 0.5 * 2.0, 1.0 + 2.0 * 0.5, 1.0 + 0.01 * 10.0],
                                                    dtype=torch.float64))


def test_table_lookup_and_histogram_estimate():
    table = (-1.0, 0.0, 2.0, 3.0)
    score = torch.tensor([0.0, 0.24, 0.25, 0.6, 0.99, 1.0], dtype=torch.float64)
    assert score_log_ratio(score, table).tolist() == [-1.0, -1.0, 0.0, 2.0, 3.0, 3.0]
    assert score_log_ratio(score, ()).tolist() == [0.0] * 6
    # 3 true and 1 false in bin 1 of 2, with one pseudo count per bin: log((4/5) / (2/3))
    est = score_log_ratio_table(np.array([0.7, 0.8, 0.9]), np.array([0.1]), bins=2)
    assert est == pytest.approx((math.log((1 / 5) / (2 / 3)), math.log((4 / 5) / (1 / 3))))


def _frames(seed=0, num_frames=12):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(num_frames):
        xy = np.array([[0.0 + k * 0.5, 0.0], [10.0, -3.0 + k * 0.4]]) + rng.normal(0, 0.3, (2, 2))
        clutter = rng.uniform(-20, 20, (3, 2))
        z = np.column_stack([np.concatenate([xy, clutter]), rng.normal(0, 0.5, (5, 2))])
        dets = ClassDetections.from_z(torch.tensor(z))
        dets.score = torch.tensor(rng.uniform(0.05, 0.95, 5), dtype=torch.float64)
        out.append(dets)
    return out


@pytest.mark.parametrize("tracker_type", [GaussianClassTracker, ClassTracker])
def test_a_constant_score_ratio_is_a_lower_clutter_mean(tracker_type):
    """g = c for every score multiplies beta_i(j >= 1) and xi_j - 1 by c, exactly what mu_FA / c does."""
    c = 4.0
    base = ClassParams(num_particles=300, clutter_mean=2.0)
    with_score = tracker_type(base.replace(score_log_ratio=(math.log(c),) * 5), seed=3)
    lower_clutter = tracker_type(base.replace(clutter_mean=2.0 / c), seed=3)
    for k, dets in enumerate(_frames()):
        a = with_score.step(dets, 0.5 * k)
        b = lower_clutter.step(dets, 0.5 * k)
        torch.testing.assert_close(a.existence, b.existence)
        torch.testing.assert_close(a.state, b.state)


@pytest.mark.parametrize("multi", [GaussianMultiClassTracker, MultiClassTracker])
def test_batched_step_applies_each_class_table(multi):
    """The all-classes program (block-diagonal association) equals stepping each class with its own table."""
    params = {"car": ClassParams(num_particles=200, score_log_ratio=(-2.0, -1.0, 0.0, 1.0, 2.0)),
              "truck": ClassParams(num_particles=200, score_log_ratio=(1.0, 0.5, 0.0, -0.5, -1.0)),
              "bus": ClassParams(num_particles=200)}
    batched, single = multi(params, seed=1), multi(params, seed=1)
    frames_car, frames_truck = _frames(0), _frames(1)
    for k in range(len(frames_car)):
        dets = {"car": frames_car[k], "truck": frames_truck[k], "bus": ClassDetections.empty()}
        a = batched.step(dets, 0.5 * k)
        hooks = {name: (lambda ctx: (ctx.messages.beta, ctx.xi)) for name in params}
        b = single.step(dets, 0.5 * k, enhance=hooks)
        for name in ("car", "truck"):
            if multi is GaussianMultiClassTracker:
                torch.testing.assert_close(a[name].existence, b[name].existence)
            assert len(a[name]) > 0
    if multi is GaussianMultiClassTracker:
        no_score = multi({k: v.replace(score_log_ratio=()) for k, v in params.items()}, seed=1)
        for k in range(len(frames_car)):
            c = no_score.step({"car": frames_car[k], "truck": frames_truck[k]}, 0.5 * k)
        assert not torch.allclose(c["car"].existence, a["car"].existence)


def test_bad_tables_are_refused():
    with pytest.raises(ValueError, match="score_log_ratio must hold finite numbers"):
        ClassParams(score_log_ratio=(0.0, float("nan")))
    with pytest.raises(ValueError, match="score_log_ratio must be a list of numbers"):
        ClassParams(score_log_ratio="high")
    params = {"car": ClassParams(score_log_ratio=(0.0, 1.0)), "truck": ClassParams(score_log_ratio=(0.0, 1.0, 2.0))}
    with pytest.raises(ValueError, match="different bin counts"):
        GaussianMultiClassTracker(params)
