"""The Gaussian belief backend: exact Kalman filter on one object, agreement with the particle backend on a
simple linear-Gaussian scene, the enhancement hook with gradients, and the Hydra selection."""

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianClassTracker, GaussianMultiClassTracker
from nebp_lightning.bp.models import ConstantAcceleration
from nebp_lightning.bp.tracker import ClassTracker, StepContext
from nebp_lightning.cli import CONFIG_DIR
from test_tracker import DT, kalman_filter, simulate_scene

D = torch.float64
CONF = str(CONFIG_DIR)


def single_object(seed: int = 0, frames: int = 12):
    rng = np.random.default_rng(seed)
    motion = ConstantAcceleration(1.0)
    f, w = motion.transition_matrix(DT).numpy(), motion.noise_gain(DT).numpy()
    x, zs = np.array([3.0, -2.0, 4.0, 1.0, 0.3, -0.2]), []
    for _ in range(frames):
        zs.append(x[:4] + rng.normal(0, [0.5, 0.5, 0.8, 0.8]))
        x = f @ x + w @ rng.normal(0, 1.0, 2)
    return zs


def test_single_object_is_exactly_a_kalman_filter():
    params = ClassParams(detection_prob=1.0, clutter_mean=1e-3, birth_mean=1e-2, meas_std_pos=0.5,
                         meas_std_vel=0.8, driving_noise_std=1.0)
    zs = single_object()
    kf_means, kf_covs = kalman_filter(zs, params)
    tracker = GaussianClassTracker(params)
    for k, z in enumerate(zs):
        tracks = tracker.step(torch.tensor(z[None], dtype=D), timestamp=k * DT)
        first = tracks.ids == 0
        assert int(first.sum()) == 1
        # With p_d = 1 and almost no clutter the association is certain: the belief is the KF posterior.
        np.testing.assert_allclose(tracks.state[first][0].numpy(), kf_means[k], rtol=0, atol=1e-6)
        np.testing.assert_allclose(tracker.pos.covariance[first][0].numpy(), kf_covs[k], rtol=1e-6, atol=1e-9)
    assert float(tracks.existence[first]) > 0.99


def test_missed_po_existence_decays_as_the_model_predicts():
    params = ClassParams(survival_prob=0.95, detection_prob=0.8, prune_threshold=1e-6)
    tracker = GaussianClassTracker(params)
    tracker.step(torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=D), 0.0)
    r = float(tracker.tracks().existence[0])
    for k in range(1, 5):
        tracks = tracker.step(torch.zeros(0, 4, dtype=D), k * DT)
        predicted = params.survival_prob * r
        r = predicted * (1 - params.detection_prob) / (predicted * (1 - params.detection_prob) + 1 - predicted)
        assert abs(float(tracks.existence[0]) - r) < 1e-12
    # Without measurements the belief is the prediction: the mean moves with the velocity.
    np.testing.assert_allclose(tracks.state[0, :2].numpy(), [4 * DT * 25 / 26, 0.0], atol=1e-9)


def test_backends_agree_on_a_linear_gaussian_scene():
    """Same detections, same parameters: the particle tracker at many particles and the Gaussian tracker
    declare the same objects with estimates and existence probabilities equal up to Monte Carlo noise."""
    params = ClassParams(num_particles=2000, clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5,
                         detection_prob=0.9, survival_prob=0.99, birth_mean=0.05, clutter_vel_max=10.0,
                         driving_noise_std=1.0)
    particle, gaussian = ClassTracker(params, seed=0), GaussianClassTracker(params)
    position_errors, existence_errors, only_one = [], [], 0
    for k, (z, _) in enumerate(simulate_scene(seed=3, num_frames=24)):
        z = torch.tensor(z, dtype=D)
        a = particle.step(z, k * DT, ego_xy=(0.0, 0.0))
        b = gaussian.step(z, k * DT, ego_xy=(0.0, 0.0))
        da, db = a.only_declared(), b.only_declared()
        for i in range(len(da)):
            dist = (db.state[:, :2] - da.state[i, :2]).norm(dim=1)
            if len(dist) and float(dist.min()) < 1.5:
                position_errors.append(float(dist.min()))
                existence_errors.append(abs(float(da.existence[i]) - float(db.existence[int(dist.argmin())])))
            else:
                only_one += 1
        only_one += max(0, len(db) and len(db.only_declared()) - len(da))
    assert len(position_errors) > 70
    assert np.median(position_errors) < 0.1 and np.max(position_errors) < 0.6, position_errors
    assert np.median(existence_errors) < 1e-3 and np.max(existence_errors) < 0.2
    assert only_one <= 3


def test_enhancement_hook_sees_the_context_and_its_messages_carry_gradients():
    params = ClassParams()
    tracker = GaussianClassTracker(params)
    start = torch.tensor([[0.0, 0.0, 1.0, 0.0], [6.0, 5.0, 0.0, 1.0]], dtype=D)
    tracker.step(start, 0.0)
    seen, scale = [], torch.tensor(0.7, dtype=D, requires_grad=True)

    def hook(context: StepContext):
        seen.append(context)
        beta = context.messages.beta
        return torch.cat([beta[:, :1], beta[:, 1:] * scale], 1), context.xi

    moved = start.clone()
    moved[:, :2] += 0.5 * start[:, 2:]
    tracks = tracker.step(moved, DT, enhance=hook)
    ctx = seen[0]
    num_legacy = len(ctx.legacy)
    assert ctx.messages.beta.shape == (num_legacy, 3) and ctx.pair_mask.shape == (num_legacy, 2)
    torch.testing.assert_close(ctx.messages.beta.sum(1), torch.ones(num_legacy, dtype=D))
    assert ctx.predicted_estimate.shape == (num_legacy, 6) and ctx.xi.shape == (2,)
    assert bool(ctx.pair_mask[ctx.messages.pair_index[:, 0], ctx.messages.pair_index[:, 1]].all())
    assert {"birth_box", "estimate", "existence", "ids"} <= set(vars(ctx.legacy))
    tracks.existence.sum().backward()
    assert scale.grad is not None and float(scale.grad.abs()) > 0
    tracker.detach()
    assert not tracker.pos.existence.requires_grad


def test_identity_hook_changes_nothing():
    def run(hook):
        tracker = GaussianClassTracker(ClassParams())
        for k in range(3):
            tracks = tracker.step(torch.tensor([[k * 0.5, 0.0, 1.0, 0.0]], dtype=D), k * DT, enhance=hook)
        return tracks
    plain, same = run(None), run(lambda ctx: (ctx.messages.beta, ctx.xi))
    torch.testing.assert_close(same.existence, plain.existence, rtol=0, atol=0)
    torch.testing.assert_close(same.state, plain.state, rtol=0, atol=0)


def test_bad_input_is_rejected_with_the_shape_named():
    tracker = GaussianClassTracker(ClassParams())
    with pytest.raises(ValueError, match=r"\[J, 4\].*\(3, 2\)"):
        tracker.step(torch.zeros(3, 2, dtype=D), 0.0)
    tracker.step(torch.zeros(0, 4, dtype=D), 1.0)
    with pytest.raises(ValueError, match="timestamps must increase"):
        tracker.step(torch.zeros(0, 4, dtype=D), 1.0)


def test_hydra_tracker_gaussian_selects_the_backend():
    from nebp_lightning.cli import to_plain
    from nebp_lightning.tracking import build_class_params, make_tracker

    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose(config_name="eval", overrides=["experiment=bp", "tracker=gaussian"])
    assert cfg.tracker.backend == "gaussian"
    params = build_class_params({**cfg.tracker.params, "roi_half_width": 54.0})
    tracker = make_tracker(to_plain(cfg.tracker), params)
    assert isinstance(tracker, GaussianMultiClassTracker)
    out = tracker.step({"car": torch.tensor([[1.0, 2.0, 0.0, 0.0]], dtype=D)}, 0.0, (0.0, 0.0))
    assert set(out) == set(params) and len(out["car"]) == 1 and len(out["bus"]) == 0


@pytest.mark.parametrize("car_outliers", [{}, dict(outlier_prob=0.1, outlier_scale=5.0)], ids=["gaussian", "mixture"])
def test_batched_multi_class_step_equals_stepping_every_class_on_its_own(car_outliers):
    """GaussianMultiClassTracker without hooks runs all classes as one program; with (identity) hooks every
    class steps on its own. Same detections: same identities, estimates and existence probabilities; also with
    the mixture noise (`tests/test_outliers.py`) on one class only."""
    base = dict(clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, survival_prob=0.99, clutter_vel_max=10.0)
    params = {"car": ClassParams(**base, detection_prob=0.9, birth_mean=0.05, driving_noise_std=1.0, **car_outliers),
              "pedestrian": ClassParams(**{**base, "meas_std_pos": 0.2}, detection_prob=0.7, birth_mean=0.1,
                                        driving_noise_std=0.5, gate_sigma=4.0),
              "bus": ClassParams()}
    frames = list(zip(simulate_scene(seed=3, num_frames=20), simulate_scene(seed=4, num_frames=20)))
    identity = {name: (lambda ctx: (ctx.messages.beta, ctx.xi)) for name in params}
    batched, single = GaussianMultiClassTracker(params), GaussianMultiClassTracker(params)
    for k, ((z_car, _), (z_ped, _)) in enumerate(frames):
        dets = {"car": torch.tensor(z_car, dtype=D), "pedestrian": torch.tensor(z_ped, dtype=D)}
        a = batched.step(dets, k * DT, (0.0, 0.0))
        b = single.step(dets, k * DT, (0.0, 0.0), enhance=identity)
        for name in params:
            assert torch.equal(a[name].ids, b[name].ids), (k, name)
            assert torch.equal(a[name].misses, b[name].misses), (k, name)
            torch.testing.assert_close(a[name].state, b[name].state, rtol=1e-7, atol=1e-7)
            torch.testing.assert_close(a[name].existence, b[name].existence, rtol=1e-6, atol=1e-9)
    assert len(a["car"]) > 3 and len(a["pedestrian"]) > 3 and len(a["bus"]) == 0


def test_switching_between_batched_and_per_class_steps_keeps_the_state():
    """The batched step keeps all classes in one joint state; per-class steps (hooks) and reading a class's
    `pos` in between must see and continue exactly that state."""
    params = {"car": ClassParams(clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, birth_mean=0.05),
              "pedestrian": ClassParams(clutter_mean=1.0, meas_std_pos=0.2, meas_std_vel=0.5, detection_prob=0.7)}
    frames = list(zip(simulate_scene(seed=5, num_frames=16), simulate_scene(seed=6, num_frames=16)))
    identity = {name: (lambda ctx: (ctx.messages.beta, ctx.xi)) for name in params}
    mixed, single = GaussianMultiClassTracker(params), GaussianMultiClassTracker(params)
    for k, ((z_car, _), (z_ped, _)) in enumerate(frames):
        dets = {"car": torch.tensor(z_car, dtype=D), "pedestrian": torch.tensor(z_ped, dtype=D)}
        a = mixed.step(dets, k * DT, (0.0, 0.0), enhance=identity if k % 5 == 2 else None)
        if k % 4 == 1:  # reading a class's state copies it out of the joint state
            assert len(mixed.trackers["car"].pos) == len(a["car"])
        b = single.step(dets, k * DT, (0.0, 0.0), enhance=identity)
        for name in params:
            assert torch.equal(a[name].ids, b[name].ids), (k, name)
            assert torch.equal(a[name].misses, b[name].misses), (k, name)
            torch.testing.assert_close(a[name].state, b[name].state, rtol=1e-7, atol=1e-7)
            torch.testing.assert_close(a[name].existence, b[name].existence, rtol=1e-6, atol=1e-9)
    assert len(a["car"]) > 3 and mixed.trackers["pedestrian"].next_id == single.trackers["pedestrian"].next_id


def test_a_deep_copy_after_a_batched_step_tracks_on_its_own():
    """copy.deepcopy of a tracker whose classes live in the joint state: the copy reads its own joint state, so
    stepping the original does not move the copy's POs."""
    import copy

    params = {"car": ClassParams(clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, birth_mean=0.05),
              "pedestrian": ClassParams(clutter_mean=1.0, meas_std_pos=0.2, meas_std_vel=0.5)}
    frames = list(zip(simulate_scene(seed=5, num_frames=6), simulate_scene(seed=6, num_frames=6)))
    dets = [{"car": torch.tensor(c, dtype=D), "pedestrian": torch.tensor(p, dtype=D)} for (c, _), (p, _) in frames]
    original, twin = GaussianMultiClassTracker(params), GaussianMultiClassTracker(params)
    for k in range(3):
        original.step(dets[k], k * DT, (0.0, 0.0))
        twin.step(dets[k], k * DT, (0.0, 0.0))
    copied = copy.deepcopy(original)
    original.step(dets[3], 3 * DT, (0.0, 0.0))  # moves the original's joint state only
    for k in range(3, 6):
        a, b = copied.step(dets[k], k * DT, (0.0, 0.0), enhance={}), twin.step(dets[k], k * DT, (0.0, 0.0))
        for name in params:
            assert torch.equal(a[name].ids, b[name].ids), (k, name)
            torch.testing.assert_close(a[name].state, b[name].state, rtol=1e-7, atol=1e-7)
