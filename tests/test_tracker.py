"""The particle BP tracker against a Kalman filter, on a simulated multi-object scene, and on edge cases."""

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.models import ConstantAcceleration
from nebp_lightning.bp.tracker import ClassTracker, MultiClassTracker

DT = 0.5


def kalman_filter(measurements, params: ClassParams):
    """Textbook KF on the tracker's own model, initialised with the tracker's birth density."""
    motion = ConstantAcceleration(params.driving_noise_std)
    f, q = motion.transition_matrix(DT).numpy(), motion.noise_covariance(DT).numpy()
    h = np.zeros((4, 6)); h[:, :4] = np.eye(4)
    r = np.diag([params.meas_std_pos**2] * 2 + [params.meas_std_vel**2] * 2)
    pv, mv = params.birth_vel_std**2, params.meas_std_vel**2
    z0 = measurements[0]
    x = np.concatenate([z0[:2], pv / (pv + mv) * z0[2:], np.zeros(2)])
    p = np.diag([params.meas_std_pos**2] * 2 + [pv * mv / (pv + mv)] * 2 + [params.birth_acc_std**2] * 2)
    means, covs = [x], [p]
    for z in measurements[1:]:
        x, p = f @ x, f @ p @ f.T + q
        s = h @ p @ h.T + r
        k = p @ h.T @ np.linalg.inv(s)
        x, p = x + k @ (z - h @ x), (np.eye(6) - k @ h) @ p
        means.append(x); covs.append(p)
    return np.array(means), np.array(covs)


def test_single_object_follows_kalman_filter():
    params = ClassParams(detection_prob=1.0, clutter_mean=1e-3, birth_mean=1e-2, num_particles=20000,
                         meas_std_pos=0.5, meas_std_vel=0.8, driving_noise_std=1.0)
    rng = np.random.default_rng(0)
    motion = ConstantAcceleration(params.driving_noise_std)
    f, w = motion.transition_matrix(DT).numpy(), motion.noise_gain(DT).numpy()
    x = np.array([3.0, -2.0, 4.0, 1.0, 0.3, -0.2])
    zs = []
    for _ in range(16):
        zs.append(x[:4] + rng.normal(0, [0.5, 0.5, 0.8, 0.8]))
        x = f @ x + w @ rng.normal(0, params.driving_noise_std, 2)
    kf_means, kf_covs = kalman_filter(zs, params)

    tracker = ClassTracker(params, seed=1)
    errors, std_ratios = [], []
    for k, z in enumerate(zs):
        tracks = tracker.step(torch.tensor(z[None], dtype=torch.float64), timestamp=k * DT)
        first = tracks.ids == 0
        assert int(first.sum()) == 1, f"frame {k}: the object's first track is gone"
        sigma = np.sqrt(np.diag(kf_covs[k]))
        errors.append((tracks.state[first][0].numpy() - kf_means[k]) / sigma)
        pos = tracker.pos  # a lazy PO (the new one of frame 0) holds its Gaussian
        spread = (pos.covariance[first][0].diagonal().sqrt() if bool(pos.lazy[first])
                  else pos.particles_of(first)[0].std(1))
        std_ratios.append(spread.numpy() / sigma)
    errors, std_ratios = np.array(errors), np.array(std_ratios)
    # Monte Carlo tolerance, in units of the KF's posterior standard deviation: the bootstrap filter's
    # error is a small fraction of it on average, and its spread matches the KF covariance.
    assert np.sqrt((errors**2).mean()) < 0.15, errors
    assert np.abs(errors).max() < 0.8, errors
    assert np.abs(std_ratios.mean(0) - 1.0).max() < 0.08, std_ratios.mean(0)
    assert float(tracks.existence[first]) > 0.99


def test_existence_of_a_missed_po_decays_as_the_model_predicts():
    params = ClassParams(num_particles=200, survival_prob=0.95, detection_prob=0.8, prune_threshold=1e-6)
    tracker = ClassTracker(params)
    tracker.step(torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=torch.float64), 0.0)
    r = float(tracker.tracks().existence[0])
    for k in range(1, 6):
        tracks = tracker.step(torch.zeros(0, 4, dtype=torch.float64), k * DT)
        predicted = params.survival_prob * r
        r = predicted * (1 - params.detection_prob) / (predicted * (1 - params.detection_prob) + 1 - predicted)
        assert abs(float(tracks.existence[0]) - r) < 1e-12


def simulate_scene(seed: int, num_frames: int = 40):
    """Objects with births and deaths, p_d 0.9, Poisson clutter over the ROI, constant-velocity truth."""
    rng = np.random.default_rng(seed)
    objects = [  # (birth frame, death frame, start x, y, vx, vy)
        (0, 40, -30.0, -10.0, 5.0, 0.5), (0, 25, 20.0, 20.0, -3.0, -2.0), (5, 40, -10.0, 30.0, 0.0, -4.0),
        (12, 34, 35.0, -30.0, -4.0, 2.0), (0, 40, 0.0, 0.0, 0.0, 0.0),
    ]
    frames = []
    for k in range(num_frames):
        zs, truth = [], {}
        for n, (b, d, x0, y0, vx, vy) in enumerate(objects):
            if b <= k < d:
                t = (k - b) * DT
                pos = np.array([x0 + vx * t, y0 + vy * t, vx, vy])
                truth[n] = pos
                if rng.random() < 0.9:
                    zs.append(pos + rng.normal(0, [0.3, 0.3, 0.5, 0.5]))
        for _ in range(rng.poisson(2.0)):
            zs.append(np.concatenate([rng.uniform(-54, 54, 2), rng.uniform(-10, 10, 2)]))
        frames.append((np.array(zs).reshape(-1, 4), truth))
    return frames


def test_multi_object_scene_identities_and_clutter():
    params = ClassParams(num_particles=2000, clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5,
                         detection_prob=0.9, survival_prob=0.99, birth_mean=0.05, clutter_vel_max=10.0,
                         driving_noise_std=1.0)
    frames = simulate_scene(seed=3)
    tracker = ClassTracker(params, seed=0)
    ids_of = {}
    false_declared = 0
    for k, (z, truth) in enumerate(frames):
        tracks = tracker.step(torch.tensor(z, dtype=torch.float64), k * DT, ego_xy=(0.0, 0.0)).only_declared()
        xy = tracks.state[:, :2].numpy()
        used = set()
        for n, pos in truth.items():
            near = np.nonzero(np.linalg.norm(xy - pos[:2], axis=1) < 2.0)[0]
            if len(near):
                ids_of.setdefault(n, []).append(int(tracks.ids[near[0]]))
                used.update(near.tolist())
        false_declared += len(xy) - len(used)
    for n, ids in ids_of.items():
        values, counts = np.unique(ids, return_counts=True)
        assert counts.max() >= 0.9 * len(ids), f"object {n}: identity not stable: {ids}"
        assert len(ids) >= 15, f"object {n} declared in only {len(ids)} frames"
    assert len(ids_of) == 5
    # Clutter: each clutter measurement may spawn a PO, but declared clutter tracks must be rare.
    assert false_declared <= 4, false_declared


def test_dying_object_track_is_removed():
    params = ClassParams(num_particles=500, clutter_mean=1.0, survival_prob=0.95)
    tracker = ClassTracker(params)
    for k in range(6):
        tracker.step(torch.tensor([[k * 2.0, 0.0, 4.0, 0.0]], dtype=torch.float64), k * DT)
    assert len(tracker.tracks().only_declared()) == 1
    for k in range(6, 30):
        tracks = tracker.step(torch.zeros(0, 4, dtype=torch.float64), k * DT)
    assert len(tracks.only_declared()) == 0 and len(tracks) == 0


finite_floats = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    z=st.lists(st.tuples(finite_floats, finite_floats, st.floats(-50, 50), st.floats(-50, 50)), max_size=6),
    std_pos=st.floats(1e-4, 1e3), std_vel=st.floats(1e-4, 1e3), noise=st.floats(1e-4, 1e3),
    p_d=st.floats(1e-3, 1.0), clutter=st.floats(1e-6, 1e3), birth=st.floats(1e-6, 1e3),
)
def test_no_nan_or_inf_anywhere(z, std_pos, std_vel, noise, p_d, clutter, birth):
    params = ClassParams(num_particles=64, meas_std_pos=std_pos, meas_std_vel=std_vel, driving_noise_std=noise,
                         detection_prob=p_d, clutter_mean=clutter, birth_mean=birth, roi_half_width=1e5)
    tracker = ClassTracker(params)
    measurements = torch.tensor(z, dtype=torch.float64).reshape(-1, 4)
    for k in range(3):
        tracks = tracker.step(measurements + k, k * DT)
        for value in (tracks.state, tracks.existence, tracker.pos.particles):
            assert torch.isfinite(value).all()
        assert ((tracks.existence >= 0) & (tracks.existence <= 1 + 1e-12)).all()
    tracks = tracker.step(torch.tensor([[1e9, -1e9, 0.0, 0.0]], dtype=torch.float64), 3 * DT)
    assert torch.isfinite(tracks.state).all() and torch.isfinite(tracks.existence).all()


def test_ten_thousand_particles_zero_pos_and_zero_measurements():
    tracker = ClassTracker(ClassParams(num_particles=10_000))
    tracks = tracker.step(torch.zeros(0, 4, dtype=torch.float64), 0.0)
    assert len(tracks) == 0
    z = torch.tensor([[0.0, 0.0, 1.0, 1.0], [20.0, 5.0, 0.0, -3.0]], dtype=torch.float64)
    for k in range(1, 4):
        tracks = tracker.step(z + torch.tensor([1.0, 1.0, 0.0, 0.0]) * k * DT, k * DT)
    assert tracker.pos.particles.shape[1:] == (6, 10_000)
    assert torch.isfinite(tracker.pos.particles).all() and len(tracks.only_declared()) == 2


def test_measurements_outside_roi_are_ignored():
    tracker = ClassTracker(ClassParams(num_particles=100))
    tracks = tracker.step(torch.tensor([[100.0, 0.0, 0.0, 0.0]], dtype=torch.float64), 0.0, ego_xy=(0.0, 0.0))
    assert len(tracks) == 0


@pytest.mark.parametrize("name,value,match", [
    ("meas_std_pos", -1.0, "meas_std_pos must be positive"),
    ("driving_noise_std", 0.0, "driving_noise_std must be positive"),
    ("detection_prob", 1.5, r"detection_prob must lie in \(0, 1\]"),
    ("detection_prob", 0.0, r"detection_prob must lie in \(0, 1\]"),
    ("survival_prob", -0.1, "survival_prob"),
    ("num_particles", 0, "num_particles must be a positive integer"),
    ("clutter_mean", math.nan, "clutter_mean must be a finite number"),
])
def test_invalid_parameters_name_the_parameter(name, value, match):
    with pytest.raises(ValueError, match=match):
        ClassParams(**{name: value})


def test_unknown_parameter_and_bad_input_errors():
    with pytest.raises(ValueError, match="unknown tracker parameter"):
        ClassParams.from_mapping({"detection_probability": 0.9}, where="tracker.classes.car")
    tracker = ClassTracker(ClassParams(num_particles=10))
    with pytest.raises(ValueError, match="NaN or inf"):
        tracker.step(torch.tensor([[math.nan, 0.0, 0.0, 0.0]], dtype=torch.float64), 0.0)
    with pytest.raises(ValueError, match=r"\[J, 4\]"):
        tracker.step(torch.zeros(2, 3, dtype=torch.float64), 0.0)
    tracker.step(torch.zeros(0, 4, dtype=torch.float64), 1.0)
    with pytest.raises(ValueError, match="timestamps must increase"):
        tracker.step(torch.zeros(0, 4, dtype=torch.float64), 1.0)
    multi = MultiClassTracker({"car": ClassParams(num_particles=10)})
    with pytest.raises(ValueError, match="unknown class"):
        multi.step({"boat": torch.zeros(0, 4, dtype=torch.float64)}, 0.0)
    # The batched multi-class step names the class with bad measurements and keeps its state.
    multi = MultiClassTracker({"car": ClassParams(num_particles=10), "bus": ClassParams(num_particles=10)})
    good = torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    multi.step({"car": good, "bus": good}, 0.0)
    with pytest.raises(ValueError, match=r"class\(es\) \['bus'\] contain NaN or inf"):
        multi.step({"car": good, "bus": torch.full((1, 4), math.inf, dtype=torch.float64)}, 0.5)
    out = multi.step({"car": good, "bus": good}, 0.5)
    assert out["car"].ids.tolist() == [0] and out["bus"].ids.tolist() == [0]


def test_gradients_flow_from_enhanced_messages_to_existence():
    tracker = ClassTracker(ClassParams(num_particles=300))
    z = torch.tensor([[0.0, 0.0, 1.0, 0.0], [10.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    tracker.step(z, 0.0)
    tracker.step(z + torch.tensor([0.5, 0.0, 0.0, 0.0]), 0.5)
    scale = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)

    def enhance(ctx):
        beta = torch.cat([ctx.messages.beta[:, :1], scale * ctx.messages.beta[:, 1:]], 1)
        return beta, 1.0 + scale * (ctx.xi - 1.0)

    tracker.step(z + torch.tensor([1.0, 0.0, 0.0, 0.0]), 1.0, enhance=enhance)
    tracker.pos.existence.sum().backward()
    assert scale.grad is not None and torch.isfinite(scale.grad) and scale.grad != 0


@pytest.mark.parametrize("model", ["constant_acceleration", "constant_velocity"])
def test_in_place_particle_prediction_is_the_transition_matrix_plus_the_noise_gain(model):
    from nebp_lightning.bp.models import make_motion_model

    motion = make_motion_model(model, 2.0)
    g = torch.Generator().manual_seed(0)
    particles = torch.randn(3, motion.state_dim, 50, generator=g, dtype=torch.float64)
    f = motion.transition_matrix(0.5)
    # Without noise: exactly F x.
    got = motion.predict_particles(particles.clone(), 0.5, noise_std=torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(got, f @ particles, rtol=1e-14, atol=1e-13)
    # With noise: F x + W u for the same draws u ~ N(0, sigma^2 I_2).
    got = motion.predict_particles(particles.clone(), 0.5, torch.Generator().manual_seed(1))
    u = 2.0 * torch.randn(3, 2, 50, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    torch.testing.assert_close(got, f @ particles + motion.noise_gain(0.5) @ u, rtol=1e-12, atol=1e-12)


def test_peak_rss_of_track_scenes_is_the_tracking_loops_alone():
    """tracking_stats.json's peak_rss_mb (interfaces.md): the loop's peak, not what loading held before it."""
    import mmap

    from nebp_lightning.data.frames import ClassDetections, Frame
    from nebp_lightning.eval.submission import TrackingSubmission
    from nebp_lightning.tracking import current_peak_rss_mb, make_tracker, track_scenes

    loading = mmap.mmap(-1, 300 << 20)  # 300 MB held by "loading" and released before tracking
    loading.write(b"x" * (300 << 20))
    before = current_peak_rss_mb()
    loading.close()
    frames = [Frame("scene", f"s{k}", 0.5 * k, (0.0, 0.0), {"car": ClassDetections.from_z(
        torch.tensor([[1.0 + k, 2.0, 2.0, 0.0]], dtype=torch.float64))}) for k in range(3)]
    tracker = make_tracker({"backend": "gaussian"}, {"car": ClassParams()})
    stats = track_scenes([("scene", frames)], tracker, TrackingSubmission([f.sample_token for f in frames]),
                         progress=False)
    peak = stats.as_dict()["peak_rss_mb"]
    assert stats.frames == 3 and 0 < peak < before - 250, (peak, before)


def test_the_tracking_bar_prints_a_few_lines_into_a_log_not_a_redraw_per_scene(capsys):
    """Off a terminal (a log file, CI, SLURM) the scene bar redraws at most every 30 s (progress.bar)."""
    from nebp_lightning.data.frames import ClassDetections, Frame
    from nebp_lightning.eval.submission import TrackingSubmission
    from nebp_lightning.tracking import make_tracker, track_scenes

    scenes = [(f"scene{s}", [Frame(f"scene{s}", f"s{s}-{k}", 0.5 * k, (0.0, 0.0), {"car": ClassDetections.from_z(
        torch.tensor([[1.0 + k, 2.0, 2.0, 0.0]], dtype=torch.float64))}) for k in range(2)]) for s in range(12)]
    tokens = [f.sample_token for _, frames in scenes for f in frames]
    tracker = make_tracker({"backend": "gaussian"}, {"car": ClassParams()})
    stats = track_scenes(scenes, tracker, TrackingSubmission(tokens), progress=True)
    redraws = capsys.readouterr().err.replace("\r", "\n").count("tracking scenes")
    assert stats.frames == 24 and 1 <= redraws <= 3, redraws
