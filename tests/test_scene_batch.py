"""Scenes stepping together (`bp.scene_batch`, `eval.scene_batch`) are tracked as each is tracked alone: the
same identities, misses and declarations, estimates and existence up to rounding, whatever their time steps,
places, lengths and slots."""

import pytest
import torch

from devices import DEVICES, no_bare_constructors
from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianMultiClassTracker
from nebp_lightning.bp.kalman import kalman_prediction
from nebp_lightning.bp.messages import gate
from nebp_lightning.bp.models import ConstantAcceleration, ConstantVelocity, PositionVelocityMeasurement
from nebp_lightning.bp.scene_batch import SceneBatchTracker, track_in_slots
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.frames import ClassDetections, Frame
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.tracking import AUTO_SCENE_BATCH, TrackingStats, check_scene_batch, track_scenes
from test_tracker import simulate_scene

D = torch.float64
# tolerance 0: every association runs all L iterations, in a batch as alone (the early stop is one test for all)
BASE = dict(clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, survival_prob=0.99, clutter_vel_max=10.0,
            birth_mean=0.05, tolerance=0.0, num_particles=300)
PARAMS = {"car": ClassParams(**BASE, driving_noise_std=1.0),
          "pedestrian": ClassParams(**{**BASE, "meas_std_pos": 0.2}, detection_prob=0.8, driving_noise_std=0.5,
                                    gate_sigma=4.0, roi_half_width=40.0),
          "bus": ClassParams(**BASE)}


def scene(index: int, num_frames: int, dts, origin=(0.0, 0.0)) -> list[Frame]:
    """A scene of cars and pedestrians around `origin` (the ego position), time steps dts (one per step)."""
    offset = torch.tensor([origin[0], origin[1], 0.0, 0.0], dtype=D)
    frames, timestamp = [], 1000.0 * index
    cars, peds = simulate_scene(10 + index, num_frames), simulate_scene(20 + index, num_frames)
    for k, ((z_car, _), (z_ped, _)) in enumerate(zip(cars, peds)):
        timestamp += dts[k - 1] if k else 0.0
        detections = {"car": ClassDetections.from_z(torch.tensor(z_car, dtype=D) + offset),
                      "pedestrian": ClassDetections.from_z(torch.tensor(z_ped, dtype=D) + offset)}
        frames.append(Frame(f"scene-{index}", f"sample-{index}-{k}", timestamp, origin, detections))
    return frames


def scenes() -> list[list[Frame]]:
    """Four scenes: time steps of 0.5 s, 0.45 s and jittered ones (per-row dt in a batch), scenes 0 and 2 at
    the same place (a batch must not pair them), scene 3 short (its slot takes the next scene)."""
    jitter = [0.5 + 0.02 * ((k * 7) % 5 - 2) for k in range(30)]
    return [scene(0, 24, [0.5] * 30), scene(1, 20, [0.45] * 30, (500.0, -300.0)), scene(2, 26, jitter),
            scene(3, 9, [0.5] * 30, (-200.0, 80.0))]


def alone(make, split):
    """{(scene, frame): {class: Tracks}} tracking each scene on its own."""
    tracker, out = make(PARAMS, seed=0), {}
    for s, frames in enumerate(split):
        tracker.reset()
        for k, frame in enumerate(frames):
            out[s, k] = tracker.step(frame.detections, frame.timestamp, frame.ego_xy)
    return out


def batched(make, split, slots, device="cpu"):
    batch, out = SceneBatchTracker(make(PARAMS, seed=0).to(device), slots), {}
    for schedule in track_in_slots(split, slots):
        for slot, (s, k) in schedule.items():
            if k == 0:
                batch.start(slot)
        step = batch.step({slot: split[s][k] for slot, (s, k) in schedule.items()})
        for slot, (s, k) in schedule.items():
            out[s, k] = step[slot]
            if k == len(split[s]) - 1:
                batch.release(slot)
    return out


def assert_same_tracks(a, b, atol=1e-7):
    assert a.keys() == b.keys()
    for key in a:
        for name in PARAMS:
            x, y = a[key][name], b[key][name]
            assert torch.equal(x.ids.cpu(), y.ids.cpu()), (key, name)
            assert torch.equal(x.misses.cpu(), y.misses.cpu()), (key, name)
            assert torch.equal(x.declared.cpu(), y.declared.cpu()), (key, name)
            torch.testing.assert_close(x.state.cpu(), y.state.cpu(), rtol=atol, atol=atol)
            torch.testing.assert_close(x.existence.cpu(), y.existence.cpu(), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("slots", [1, 2, 3, 8])
def test_gaussian_scenes_in_a_batch_track_as_alone(slots):
    split = scenes()
    reference, got = alone(GaussianMultiClassTracker, split), batched(GaussianMultiClassTracker, split, slots)
    assert_same_tracks(got, reference)
    assert sum(len(t["car"]) for t in reference.values()) > 100  # the scenes are not empty
    assert max(int(t["pedestrian"].ids.max()) for t in reference.values() if len(t["pedestrian"])) > 3


def test_particle_scenes_in_one_slot_track_bit_for_bit_as_the_batched_tracker():
    """One slot is the batched program of `MultiClassTracker` on the same random stream: the same numbers."""
    split = [scene(0, 12, [0.5] * 30), scene(1, 10, [0.45] * 30, (500.0, -300.0))]
    assert_same_tracks(batched(MultiClassTracker, split, 1), alone(MultiClassTracker, split), atol=0.0)


def test_particle_scenes_with_their_own_time_steps_track_like_the_gaussian_backend():
    """Two particle scenes in one batch with different time steps (per-row dt for particles and lazy POs):
    each follows its objects as the closed-form backend does (the same identities of the objects, estimates
    within the particle noise)."""
    split = [scene(0, 16, [0.5] * 30), scene(1, 16, [0.45] * 30, (500.0, -300.0))]
    particle = batched(lambda p, seed: MultiClassTracker({n: c.replace(num_particles=3000) for n, c in p.items()},
                                                         seed=seed), split, 2)
    gaussian = alone(GaussianMultiClassTracker, split)
    for s in range(2):
        last = (s, 15)
        for name in ("car", "pedestrian"):
            a, b = particle[last][name].only_declared(), gaussian[last][name].only_declared()
            assert len(a) == len(b) >= 3, (s, name)
            distance = torch.cdist(a.state[:, :2], b.state[:, :2]).min(1).values
            assert float(distance.max()) < 0.5, (s, name, distance)


def test_per_po_time_steps_in_the_motion_model_and_the_kalman_prediction():
    """F, W, Q and the particle prediction with one dt per PO equal those of each PO's own dt."""
    dt = torch.tensor([0.5, 0.45, 0.1], dtype=D)
    std = torch.tensor([1.0, 2.0, 3.0], dtype=D)
    for model in (ConstantAcceleration(1.3), ConstantVelocity(0.7)):
        f, w = model.transition_matrix(dt), model.noise_gain(dt)
        q = model.noise_covariance(dt, noise_std=std)
        particles = torch.randn(3, model.state_dim, 40, dtype=D, generator=torch.Generator().manual_seed(0))
        moved = model.predict_particles(particles.clone(), dt, torch.Generator().manual_seed(1), noise_std=std)
        u = torch.randn(3, 2, 40, dtype=D, generator=torch.Generator().manual_seed(1))
        mean, cov = torch.randn(3, model.state_dim, dtype=D), torch.eye(model.state_dim, dtype=D).repeat(3, 1, 1)
        pred_mean, pred_cov = kalman_prediction(mean, cov, f, q)
        for k in range(3):
            fk, wk = model.transition_matrix(float(dt[k])), model.noise_gain(float(dt[k]))
            torch.testing.assert_close(f[k], fk, rtol=0, atol=1e-15)
            torch.testing.assert_close(w[k], wk, rtol=0, atol=1e-15)
            torch.testing.assert_close(q[k], std[k] ** 2 * wk @ wk.T, rtol=1e-14, atol=1e-15)
            torch.testing.assert_close(moved[k], fk @ particles[k] + std[k] * wk @ u[k], rtol=1e-12, atol=1e-12)
            want_mean, want_cov = kalman_prediction(mean[k:k + 1], cov[k:k + 1], fk, q[k])
            torch.testing.assert_close(pred_mean[k], want_mean[0], rtol=1e-14, atol=1e-14)
            torch.testing.assert_close(pred_cov[k], want_cov[0], rtol=1e-14, atol=1e-14)


class Boxes(list):
    add = list.extend


def test_track_scenes_with_a_scene_batch_writes_the_boxes_of_one_scene_at_a_time():
    split = scenes()
    named = [(frames[0].scene_token, frames) for frames in split]
    boxes = {}
    for scene_batch in (1, 3):
        out, stats = Boxes(), TrackingStats()
        track_scenes(named, GaussianMultiClassTracker(PARAMS), out, OutputPolicy(), progress=False, stats=stats,
                     first_index=5, scene_batch=scene_batch)
        assert stats.frames == sum(len(f) for f in split) == len(stats.frame_seconds)
        boxes[scene_batch] = sorted(out, key=lambda b: (b.sample_token, b.tracking_id))
    assert len(boxes[1]) == len(boxes[3]) > 200
    for a, b in zip(boxes[1], boxes[3]):
        assert (a.sample_token, a.tracking_id, a.tracking_name) == (b.sample_token, b.tracking_id, b.tracking_name)
        assert a.tracking_id.split("-")[0] in {"5", "6", "7", "8"}
        assert a.translation == pytest.approx(b.translation, abs=1e-6)
        assert a.tracking_score == pytest.approx(b.tracking_score, abs=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("make", [MultiClassTracker, GaussianMultiClassTracker], ids=["particle", "gaussian"])
def test_scene_batch_creates_every_tensor_on_the_inputs_device(make, device):
    split = [scene(0, 6, [0.5] * 30), scene(1, 6, [0.45] * 30, (500.0, -300.0))]
    with no_bare_constructors():
        out = batched(make, split, 2, device)
    for tracks in out.values():
        for name, t in tracks.items():
            for field, value in vars(t).items():
                assert value.device.type == device, (name, field, value.device)
    if make is GaussianMultiClassTracker:
        assert_same_tracks(out, alone(make, split))


def test_slot_misuse_and_bad_settings_are_refused():
    split = scenes()
    batch = SceneBatchTracker(GaussianMultiClassTracker(PARAMS), 2)
    with pytest.raises(ValueError, match=r"slot\(s\) \[0\] got a frame without start\(\)"):
        batch.step({0: split[0][0]})
    batch.start(0)
    batch.start(1)
    with pytest.raises(ValueError, match=r"slot\(s\) \[1\] hold a scene but have no frame"):
        batch.step({0: split[0][0]})
    with pytest.raises(ValueError, match="slot must be in"):
        batch.start(2)
    batch.step({0: split[0][1], 1: split[1][0]})
    with pytest.raises(ValueError, match="timestamps must increase.*scene-0"):
        batch.step({0: split[0][0], 1: split[1][1]})
    bad = split[1][1].detections["pedestrian"]
    bad.z[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"measurements of class\(es\) \['pedestrian \(scene scene-1\)'\] contain NaN"):
        batch.step({0: split[0][2], 1: split[1][1]})
    with pytest.raises(ValueError, match="at least 1"):
        SceneBatchTracker(GaussianMultiClassTracker(PARAMS), 0)
    for bad in (0, -1, 1.5, True, "2", "automatic", None):
        with pytest.raises(ConfigError, match="eval.scene_batch must be a positive integer or auto"):
            check_scene_batch(bad)
    with pytest.raises(ConfigError, match="only in BP without networks"):
        check_scene_batch(4, networks=True)
    assert check_scene_batch(4) == 4 and check_scene_batch(1, networks=True) == 1
    assert check_scene_batch("auto", backend="gaussian") == AUTO_SCENE_BATCH > 1
    assert check_scene_batch("auto", backend="particle") == 1 == check_scene_batch("auto", networks=True)


def test_the_gate_over_same_class_pairs_gives_the_dense_gates_pairs():
    """`gate(layout="classes")` (what a scene batch's many class rows take) visits sum_c I_c J_c pairs and
    returns exactly the pairs, in the order, of the dense I x J gate."""
    generator = torch.Generator().manual_seed(0)
    params = [ClassParams(gate_sigma=2.0 + 0.3 * k, meas_std_pos=0.2 + 0.05 * k) for k in range(7)]
    table = ClassTable.build(params, [ConstantAcceleration(1.0)] * 7,
                             [PositionVelocityMeasurement(p.meas_std_pos, p.meas_std_vel) for p in params], D)
    total = 0
    for num_pos, num_meas in [(0, 5), (5, 0), (1, 1), (40, 3), (300, 120), (250, 90)]:
        cls = torch.randint(0, 7, (num_pos,), generator=generator)
        zcls = torch.sort(torch.randint(1, 7, (num_meas,), generator=generator)).values  # class 0: no measurement
        mean = torch.rand(num_pos, 4, generator=generator, dtype=D) * 6
        var = torch.rand(num_pos, 4, generator=generator, dtype=D)
        z = torch.rand(num_meas, 4, generator=generator, dtype=D) * 6
        dense = gate(mean, var, cls, z, zcls, table, "dense")
        assert torch.equal(gate(mean, var, cls, z, zcls, table, "classes"), dense)
        total += len(dense)
    assert total > 1000


@pytest.mark.parametrize("make", [MultiClassTracker, GaussianMultiClassTracker], ids=["particle", "gaussian"])
def test_frames_held_as_pairs_track_as_dense_ones(make, monkeypatch):
    """Above 20,000 PO-measurement entries (a large frame, a scene batch) the gate visits the same-class
    pairs and beta and p_legacy are held as column 0 and the pairs (`PairMatrix`): the same tracks as the
    dense matrices of a small frame (thresholds forced here to 0 and to infinity)."""
    import nebp_lightning.bp.association as association
    import nebp_lightning.bp.messages as messages

    split = scenes()
    results = {}
    for name, limit in (("pairs", 0), ("dense", 10**12)):
        for module, constant in ((association, "PAIRS_MIN_ENTRIES"), (messages, "PAIRS_MIN_ENTRIES"),
                                 (messages, "GATE_DENSE_MAX_ENTRIES")):
            monkeypatch.setattr(module, constant, limit)
        results[name] = batched(make, split, 3)
    assert_same_tracks(results["pairs"], results["dense"], atol=1e-6)
