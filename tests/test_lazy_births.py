"""Lazy births (`ParticleBeliefs`, `ClassParams.lazy_births`): a new PO stays Gaussian, Kalman-predicted,
until first gated, and then draws particles with the distribution the eagerly born and predicted cloud has."""

import math

import numpy as np
import pytest
import torch

from devices import no_bare_constructors
from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.models import ConstantAcceleration
from nebp_lightning.bp.tracker import ClassTracker, MultiClassTracker

DT = 0.5
PARAMS = ClassParams(num_particles=20_000, prune_threshold=1e-9, driving_noise_std=1.5, meas_std_vel=0.8)
Z0 = [3.0, -2.0, 4.0, 1.0]
NO_MEASUREMENTS = torch.zeros(0, 4, dtype=torch.float64)


def kalman_prediction(params: ClassParams, z0, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The birth posterior of z0 (uniform position prior, N(0, s_b^2) velocity, N(0, s_a^2) acceleration,
    with f(z0 | x)) predicted `steps` times with the constant-acceleration model, in numpy."""
    motion = ConstantAcceleration(params.driving_noise_std)
    f, q = motion.transition_matrix(DT).numpy(), motion.noise_covariance(DT).numpy()
    pv, mv = params.birth_vel_std**2, params.meas_std_vel**2
    x = np.concatenate([z0[:2], pv / (pv + mv) * np.asarray(z0[2:]), np.zeros(2)])
    p = np.diag([params.meas_std_pos**2] * 2 + [pv * mv / (pv + mv)] * 2 + [params.birth_acc_std**2] * 2)
    for _ in range(steps):
        x, p = f @ x, f @ p @ f.T + q
    return x, p


def moments_agree(particles: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> bool:
    """Samples [d, n] have mean and covariance (mean, cov), within 5 standard errors: whitened by cov's
    Cholesky factor L, the sample mean is ~N(0, I/n) and the sample covariance ~I (entries' sd ~ sqrt(2/n))."""
    n = particles.shape[1]
    white = np.linalg.solve(np.linalg.cholesky(cov), particles - mean[:, None])
    sample_cov = np.cov(white)
    return bool(np.abs(white.mean(1)).max() < 5 / math.sqrt(n)
                and np.abs(sample_cov - np.eye(len(mean))).max() < 5 * math.sqrt(2 / n))


def born_and_predicted(lazy: bool, steps: int, seed: int = 0) -> ClassTracker:
    """One PO born at Z0, then `steps` frames without measurements."""
    tracker = ClassTracker(PARAMS.replace(lazy_births=lazy), seed=seed)
    tracker.step(torch.tensor([Z0], dtype=torch.float64), 0.0)
    for k in range(1, steps + 1):
        tracker.step(NO_MEASUREMENTS, k * DT)
    return tracker


@pytest.mark.parametrize("steps", [0, 1, 5])
def test_materialised_particles_of_a_lazy_po_have_the_kalman_prediction_of_the_birth_posterior(steps):
    mean, cov = kalman_prediction(PARAMS, Z0, steps)
    lazy = born_and_predicted(True, steps)
    pos = lazy.pos
    assert len(pos) == 1 and bool(pos.lazy[0]) and len(pos.particles) == 0
    np.testing.assert_allclose(pos.mean[0].numpy(), mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pos.covariance[0].numpy(), cov, rtol=1e-10, atol=1e-12)
    lazy.beliefs.materialise(pos, torch.tensor([0]))
    assert not bool(pos.lazy[0])
    cloud = pos.particles_of(torch.tensor([0]))[0].double().numpy()
    assert moments_agree(cloud, mean, cov)
    # the eager path's cloud (drawn at birth, predicted particle by particle) has the same moments
    eager = born_and_predicted(False, steps).pos
    assert moments_agree(eager.particles_of(torch.tensor([0]))[0].double().numpy(), mean, cov)
    # negative controls: the check detects a covariance 10 % off, or one that misses the driving noise
    assert not moments_agree(cloud, mean, 1.1 * cov)
    if steps:
        assert not moments_agree(cloud, mean, kalman_prediction(PARAMS.replace(driving_noise_std=1.2), Z0, steps)[1])


def test_a_lazy_pos_estimate_and_existence_are_the_eager_paths_expectation():
    lazy, eager = born_and_predicted(True, 4).tracks(), born_and_predicted(False, 4).tracks()
    mean, cov = kalman_prediction(PARAMS, Z0, 4)
    np.testing.assert_allclose(lazy.state[0].numpy(), mean, rtol=1e-12, atol=1e-12)  # exactly the Gaussian's mean
    sd = np.sqrt(np.diag(cov) / PARAMS.num_particles)
    assert np.all(np.abs(eager.state[0].numpy() - mean) < 5 * sd)  # the eager MMSE: that mean + MC error
    # without gated pairs the existence does not depend on the particles: equal
    torch.testing.assert_close(lazy.existence, eager.existence, rtol=1e-12, atol=0.0)
    # first gated (materialised, then updated): the existence agrees within the Monte Carlo error of beta
    z = torch.tensor([list(mean[:4] + np.array([0.3, -0.2, 0.4, 0.1]))], dtype=torch.float64)
    after = [born_and_predicted(lazy_births, 4).step(z, 5 * DT) for lazy_births in (True, False)]
    assert abs(float(after[0].existence[0]) - float(after[1].existence[0])) < 1e-2
    np.testing.assert_allclose(after[0].state[0, :4].numpy(), after[1].state[0, :4].numpy(), atol=0.1)


def scene(frames: int = 12, seed: int = 0) -> list[torch.Tensor]:
    """Three objects (one appears at frame 4, one stops being detected at frame 8) and uniform clutter."""
    rng = np.random.default_rng(seed)
    x = np.array([[0.0, 0.0, 3.0, 1.0], [10.0, -5.0, -2.0, 0.5], [-8.0, 6.0, 0.5, -3.0]])
    out = []
    for k in range(frames):
        x[:, :2] += DT * x[:, 2:]
        visible = [0] + ([1] if k < 8 else []) + ([2] if k >= 4 else [])
        z = x[visible] + rng.normal(0, [0.3, 0.3, 0.5, 0.5], (len(visible), 4))
        clutter = np.concatenate([rng.uniform(-40, 40, (3, 2)), rng.uniform(-15, 15, (3, 2))], 1)
        out.append(torch.tensor(np.concatenate([z, clutter]), dtype=torch.float64))
    return out


def test_eager_and_lazy_births_give_the_same_tracks_within_monte_carlo_error():
    params = ClassParams(num_particles=5000, clutter_mean=3.0, meas_std_pos=0.3, meas_std_vel=0.5, birth_mean=0.2,
                         roi_half_width=40.0)
    tracks = {}
    for lazy in (True, False):
        tracker = ClassTracker(params.replace(lazy_births=lazy), seed=3)
        tracks[lazy], lazy_pos = [], 0
        for k, z in enumerate(scene()):
            tracks[lazy].append(tracker.step(z, k * DT).only_declared())
            lazy_pos += int(tracker.pos.lazy.sum())
        assert (lazy_pos > 0) == lazy  # the clutter's new POs stay lazy
    for k, (lazy, eager) in enumerate(zip(tracks[True], tracks[False])):
        assert lazy.ids.tolist() == eager.ids.tolist(), k
        np.testing.assert_allclose(lazy.state[:, :4].numpy(), eager.state[:, :4].numpy(), atol=0.3, err_msg=str(k))
        np.testing.assert_allclose(lazy.existence.numpy(), eager.existence.numpy(), atol=0.02, err_msg=str(k))
    assert [len(t) for t in tracks[True]][-1] == 2  # the undetected object was dropped, the other two kept


def test_lazy_births_create_no_tensor_off_the_inputs_device_and_mix_with_particle_pos():
    tracker = MultiClassTracker({"car": ClassParams(num_particles=300), "pedestrian": ClassParams(num_particles=300)})
    frames = scene()
    with no_bare_constructors():
        for k, z in enumerate(frames):
            tracker.step({"car": z, "pedestrian": z[1:] + 2.0}, k * DT)
        pos = tracker.trackers["car"].pos  # copied out of the joint state
        assert bool(pos.lazy.any()) and bool((~pos.lazy).any())
        assert len(pos.particles) == int((~pos.lazy).sum())
        tracker.trackers["car"].step(frames[0], len(frames) * DT)  # per-class, then re-stacked on the next batched step
        tracker.step({"car": frames[1]}, (len(frames) + 1) * DT)
    assert all(torch.isfinite(t.pos.particles).all() for t in tracker.trackers.values())
