"""The outlier component of the measurement model (`tracker.params.outlier_prob`, not in the paper): the scale
mixture against a hand computation, the Gaussian backend's update against two Kalman posteriors, the particle
backend's messages against the closed form, the paper's model at w = 0, and what a user buys with it."""

import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianClassTracker, kalman_messages
from nebp_lightning.bp.messages import gated_messages
from nebp_lightning.bp.models import ConstantAcceleration, PositionVelocityMeasurement
from nebp_lightning.bp.table import ClassTable, birth_belief
from nebp_lightning.bp.tracker import ClassTracker
from nebp_lightning.cli import CONFIG_DIR
from nebp_lightning.errors import ConfigError
from test_tracker import DT, simulate_scene

D = torch.float64


def gaussian_density(residual, var):
    """N(residual; 0, diag(var)) by hand, numpy."""
    residual, var = np.asarray(residual), np.asarray(var)
    return float(np.exp(-0.5 * (residual**2 / var).sum()) / np.sqrt((2 * np.pi) ** len(var) * np.prod(var)))


def test_likelihood_is_the_scale_mixture():
    model = PositionVelocityMeasurement(0.4, 0.9, outlier_prob=0.2, outlier_scale=5.0)
    z, hx = np.array([1.3, -0.2, 2.0, 0.1]), np.array([0.1, 0.4, 1.5, -0.3])
    inlier = gaussian_density(z - hx, [0.16, 0.16, 0.81, 0.81])
    outlier = gaussian_density(z - hx, [4.0, 4.0, 0.81, 0.81])  # (5 * 0.4)^2 in position, velocity unchanged
    got = float(model.log_likelihood(torch.tensor(z), torch.tensor(hx)))
    assert got == pytest.approx(math.log(0.8 * inlier + 0.2 * outlier), rel=1e-12)
    plain = PositionVelocityMeasurement(0.4, 0.9)
    assert float(plain.log_likelihood(torch.tensor(z), torch.tensor(hx))) == pytest.approx(math.log(inlier), rel=1e-12)


def test_gaussian_update_is_the_moment_matched_mixture_of_two_kalman_posteriors():
    """One PO, p_d = 1 and almost no clutter or births: the association is certain, so the updated belief is the
    mixture of the Kalman posteriors under R and R_out, weighted by (1 - w) N(z; Hm, S) and w N(z; Hm, S_out)."""
    w, k = 0.1, 4.0
    params = ClassParams(detection_prob=1.0, clutter_mean=1e-3, birth_mean=1e-3, meas_std_pos=0.4, meas_std_vel=0.8,
                         driving_noise_std=1.0, outlier_prob=w, outlier_scale=k, gate_sigma=8.0)
    tracker = GaussianClassTracker(params)
    for step in range(4):
        tracker.step(torch.tensor([[step * 0.5, 0.0, 1.0, 0.0]], dtype=D), step * DT)
    m, p = tracker.pos.mean[0].numpy(), tracker.pos.covariance[0].numpy()
    motion = ConstantAcceleration(params.driving_noise_std)
    f, q = motion.transition_matrix(DT).numpy(), motion.noise_covariance(DT).numpy()
    m, p = f @ m, f @ p @ f.T + q
    z = np.array([2.0 + 1.0, 0.4, 1.0, 0.0])  # 1 m ahead, 0.4 m aside of where the object is
    h = np.zeros((4, 6))
    h[:, :4] = np.eye(4)
    means, covs, weights = [], [], []
    for prob, pos_var in ((1 - w, 0.16), (w, 0.16 * k * k)):
        s = h @ p @ h.T + np.diag([pos_var, pos_var, 0.64, 0.64])
        gain = p @ h.T @ np.linalg.inv(s)
        means.append(m + gain @ (z - h @ m))
        covs.append((np.eye(6) - gain @ h) @ p)
        weights.append(prob * np.exp(-0.5 * (z - h @ m) @ np.linalg.solve(s, z - h @ m)) / np.sqrt(np.linalg.det(s)))
    weights = np.array(weights) / sum(weights)
    mean = sum(a * b for a, b in zip(weights, means))
    cov = sum(a * (c + np.outer(b - mean, b - mean)) for a, b, c in zip(weights, means, covs))
    assert 0.05 < weights[1] < 0.95  # both components matter for this box
    tracks = tracker.step(torch.tensor(z[None], dtype=D), 4 * DT)
    first = tracks.ids == 0
    np.testing.assert_allclose(tracks.state[first][0].numpy(), mean, rtol=0, atol=1e-6)
    np.testing.assert_allclose(tracker.pos.covariance[first][0].numpy(), cov, rtol=1e-5, atol=1e-8)


def test_particle_messages_agree_with_the_closed_form():
    """beta of the particle backend (a Monte Carlo integral of the mixture likelihood over particles drawn from
    the predicted Gaussian) against the Gaussian backend's closed form, and the re-weighted particles' mean
    against the moment-matched pair posterior."""
    params = ClassParams(outlier_prob=0.15, outlier_scale=4.0, meas_std_pos=0.4, meas_std_vel=0.8, gate_sigma=8.0)
    model = PositionVelocityMeasurement(0.4, 0.8, 0.15, 4.0)
    table = ClassTable.build([params], [ConstantAcceleration(params.driving_noise_std)], [model], D)
    mean = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0, 1.0, 0.0, 0.0]], dtype=D)
    cov = torch.diag(torch.tensor([0.3, 0.2, 0.5, 0.5, 0.1, 0.1], dtype=D)).expand(2, 6, 6).clone()
    existence = torch.tensor([0.9, 0.6], dtype=D)
    z = torch.tensor([[0.3, -0.1, 1.2, 0.0], [2.6, 0.5, 1.0, 0.1], [11.0, 1.5, 0.0, 1.0]], dtype=D)
    pair_index = torch.tensor([[0, 0], [0, 1], [1, 2]])
    cls = torch.zeros(2, dtype=torch.long)
    closed = kalman_messages(mean, cov, existence, z, pair_index, table.meas_var[0], table.ratio_const[0],
                             table.detection[0], (table.outlier_log_prob[cls], table.outlier_var[cls]))
    generator = torch.Generator().manual_seed(0)
    draws = torch.randn(2, 6, 400_000, dtype=D, generator=generator)
    particles = mean[:, :, None] + torch.sqrt(torch.diagonal(cov, dim1=1, dim2=2))[:, :, None] * draws
    sampled = gated_messages(particles, mean[:, :4], existence, cls, z, pair_index, table)
    torch.testing.assert_close(sampled.beta, closed.beta, rtol=0.01, atol=1e-3)
    weighted = (particles[pair_index[:, 0]] * sampled.shape[:, None, :]).mean(2)  # [K, d]
    torch.testing.assert_close(weighted, closed.pair_mean, rtol=0, atol=0.01)


def test_zero_outlier_prob_is_the_papers_gaussian_bit_for_bit():
    plain = dict(clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, birth_mean=0.05, num_particles=300)
    table = ClassTable.build([ClassParams(**plain)], [ConstantAcceleration(2.0)],
                             [PositionVelocityMeasurement(0.3, 0.5, 0.0, 7.0)], D)
    assert not table.has_outliers and torch.equal(table.gate_var, table.meas_var)
    for make in (GaussianClassTracker, ClassTracker):
        a, b = make(ClassParams(**plain)), make(ClassParams(**plain, outlier_scale=7.0))
        for step, (z, _) in enumerate(simulate_scene(seed=2, num_frames=12)):
            ta = a.step(torch.tensor(z, dtype=D), step * DT, ego_xy=(0.0, 0.0))
            tb = b.step(torch.tensor(z, dtype=D), step * DT, ego_xy=(0.0, 0.0))
            assert torch.equal(ta.ids, tb.ids) and torch.equal(ta.state, tb.state)
            assert torch.equal(ta.existence, tb.existence)


@pytest.mark.parametrize("make", [GaussianClassTracker, ClassTracker])
def test_a_displaced_box_pulls_the_track_less_and_starts_no_po(make):
    """What the component is for: an object's box lands off for one frame. 2 m off, the Gaussian model moves the
    PO's estimate about 1 m towards it; the mixture barely moves it. 3 m off, the Gaussian model gates the box
    out and it starts a new PO; with the mixture the object's PO takes it."""
    def run(outlier_prob, offset):
        tracker = make(ClassParams(outlier_prob=outlier_prob, outlier_scale=6.0, meas_std_pos=0.3, meas_std_vel=0.5,
                                   detection_prob=0.95, clutter_mean=2.0, birth_mean=0.05, num_particles=3000))
        for step in range(7):
            x = step * DT * 4.0
            tracks = tracker.step(torch.tensor([[x + (offset if step == 6 else 0.0), 0.0, 4.0, 0.0]], dtype=D),
                                  step * DT, ego_xy=(0.0, 0.0))
        return float((tracks.state[tracks.ids == 0, 0] - x).abs()), len(tracks)

    (gaussian_error, _), (mixture_error, _) = run(0.0, 2.0), run(0.1, 2.0)
    assert gaussian_error > 0.7 and mixture_error < 0.15, (gaussian_error, mixture_error)
    assert run(0.0, 3.0)[1] == 2 and run(0.1, 3.0)[1] == 1


def test_birth_belief_has_the_mixtures_position_variance():
    _, var = birth_belief(ClassParams(meas_std_pos=0.5, outlier_prob=0.2, outlier_scale=3.0), 6)
    assert var[0] == var[1] == pytest.approx((0.8 + 0.2 * 9.0) * 0.25)
    assert birth_belief(ClassParams(meas_std_pos=0.5), 6)[1][0] == 0.25


@pytest.mark.parametrize("field, value, message", [
    ("outlier_prob", 1.0, r"outlier_prob must lie in \[0, 1\)"),
    ("outlier_prob", -0.1, r"outlier_prob must lie in \[0, 1\)"),
    ("outlier_scale", 0.5, "outlier_scale must be at least 1"),
])
def test_bad_values_are_refused_with_the_field_named(field, value, message):
    with pytest.raises(ConfigError, match=message):
        ClassParams(**{field: value})


def test_hydra_overrides_reach_every_class():
    from nebp_lightning.tracking import build_class_params

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(config_name="eval", overrides=["experiment=bp", "tracker.params.outlier_prob=0.05",
                                                     "tracker.params.outlier_scale=4"])
    params = build_class_params({**cfg.tracker.params, "roi_half_width": 54.0})
    assert {(p.outlier_prob, p.outlier_scale) for p in params.values()} == {(0.05, 4.0)}
