"""The NEBP+ hook: features encoded for all classes in one batch equal the per-class computation, and the
measurements' BEV patches kept across epochs give the losses and gradients of fresh ones."""

from functools import partial

import pytest
import torch

from nebp_lightning.bp import ClassParams, MultiClassTracker
from nebp_lightning.bp.gaussian import GaussianMultiClassTracker
from nebp_lightning.data.bev import PatchCache
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, detections_path, ensure_dataset
from nebp_lightning.lit.enhancer import FrameEnhancer, FrameHooks, frame_hooks, make_bev_source
from nebp_lightning.nn import BevEncoder, BevInputs, ClutterNetwork, FalseAlarmNetwork, NebpPlusNetworks


@pytest.mark.parametrize("heat_class_aligned", [False, True])
def test_batched_precompute_matches_per_class_features(tmp_path, heat_class_aligned):
    config = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=3.0)
    root = ensure_dataset(config, tmp_path / "data")
    source = NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT))
    frames = source.frames(source.scene_tokens[0])
    bev = make_bev_source("synthetic", root)
    torch.manual_seed(0)
    networks = NebpPlusNetworks(encoder=partial(BevEncoder, patch_size=bev.patch_size,
                                                heat_class_aligned=heat_class_aligned))
    params = {name: ClassParams(num_particles=50) for name in TRACKING_CLASSES}
    tracker, twin = MultiClassTracker(params), MultiClassTracker(params)  # a deepcopy would share the joint state
    for t in (tracker, twin):
        t.step(frames[0].detections, frames[0].timestamp, frames[0].ego_xy)
    frame = frames[1]

    batched = frame_hooks(networks, bev, frame, frames[0].sample_token, record=True)
    per_class = FrameEnhancer(networks, bev, frame.sample_token, frames[0].sample_token, record=True)
    with torch.no_grad():  # hooks without `joint`: class by class, the features encoded by `prepare`
        tracker.step(frame.detections, frame.timestamp, frame.ego_xy,
                     FrameHooks(dict(batched.hooks(TRACKING_CLASSES)), batched.prepare))
        twin.step(frame.detections, frame.timestamp, frame.ego_xy, dict(per_class.hooks(TRACKING_CLASSES)))
    assert len(batched.records) == len(per_class.records) > 0
    assert any(len(r.context.legacy) and len(r.context.detections) for r in batched.records)
    for a, b in zip(batched.records, per_class.records):
        torch.testing.assert_close(a.out.f_rho, b.out.f_rho, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(a.out.f_omega, b.out.f_omega, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bev_name, heat_class_aligned", [("synthetic", False), ("synthetic", True), (None, False)])
def test_step_of_all_classes_with_the_networks_equals_the_per_class_steps(tmp_path, bev_name, heat_class_aligned):
    """NEBP+ sees every class at once (`FrameHooks.joint`): the tracks, each class's record (coefficients,
    enhanced messages, pairs, POs) and the gradients of the losses equal those of stepping class by class
    (D_Clu's legacy-PO proximity too: the stacked POs of other classes do not count)."""
    config = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=3.0)
    root = ensure_dataset(config, tmp_path / "data")
    source = NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT))
    frames = source.frames(source.scene_tokens[0])[:4]
    bev = make_bev_source(bev_name, root if bev_name else None)
    torch.manual_seed(0)
    networks = NebpPlusNetworks(encoder=partial(BevEncoder, patch_size=bev.patch_size,
                                                heat_class_aligned=heat_class_aligned),
                                false_alarm=partial(FalseAlarmNetwork,
                                                    inputs=["box", "shape", "heat", "score", "class"]),
                                clutter=ClutterNetwork, bev=BevInputs(available=bev.has_features))
    networks.init_near_bp(1.0, 0.0)  # f_rho > 0 on many pairs: the affinity term moves the association
    torch.nn.init.normal_(networks.clutter.net[-1].weight)  # D_Clu starts at m = 1: make it weigh the messages
    # converged associations: 20 iterations leave crowded car frames sensitive to rounding (~1e-6 m apart)
    params = {name: ClassParams(tolerance=0.0, num_iterations=200) for name in TRACKING_CLASSES}
    joint, per_class = GaussianMultiClassTracker(params), GaussianMultiClassTracker(params)
    totals, prev = {}, None
    for frame in frames:
        tracks = {}
        for key, tracker in (("joint", joint), ("per_class", per_class)):
            enhancer = frame_hooks(networks, bev, frame, prev, record=True)
            hooks = enhancer.hooks(TRACKING_CLASSES)
            tracks[key] = tracker.step(frame.detections, frame.timestamp, frame.ego_xy,
                                       hooks if key == "joint" else dict(hooks))
            totals.setdefault(key, []).append(enhancer.records)
        prev = frame.sample_token
        for name in TRACKING_CLASSES:
            a, b = tracks["joint"][name], tracks["per_class"][name]
            assert torch.equal(a.ids, b.ids)
            torch.testing.assert_close(a.state, b.state, rtol=1e-6, atol=1e-6)  # float32 networks
            torch.testing.assert_close(a.existence, b.existence, rtol=1e-6, atol=1e-6)
    records = {key: [r for frame_records in value for r in frame_records] for key, value in totals.items()}
    assert len(records["joint"]) == len(records["per_class"]) > 0
    assert any(bool(r.context.pair_mask.any()) for r in records["joint"])
    for a, b in zip(records["joint"], records["per_class"]):
        assert a.class_name == b.class_name
        assert torch.equal(a.context.legacy.ids, b.context.legacy.ids)
        assert torch.equal(a.context.pair_mask, b.context.pair_mask)
        assert torch.equal(a.context.detections.gt_instance, b.context.detections.gt_instance)
        for field in ("beta_enh", "xi_enh", "f_rho", "f_omega", "f_omega_logit"):
            torch.testing.assert_close(getattr(a.out, field), getattr(b.out, field), rtol=1e-5, atol=1e-6)
    grads = {}
    for key, value in records.items():
        networks.zero_grad()
        sum(r.out.f_rho.sum() + r.out.f_omega_logit.sum() for r in value).backward()
        grads[key] = [p.grad.clone() for p in networks.parameters() if p.grad is not None]
    assert len(grads["joint"]) == len(grads["per_class"]) > 0
    for a, b in zip(grads["joint"], grads["per_class"]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_hook_gives_the_false_alarm_network_the_class(tmp_path):
    config = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=2.0)
    root = ensure_dataset(config, tmp_path / "data")
    source = NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT))
    frame = source.frames(source.scene_tokens[0])[0]
    torch.manual_seed(0)
    networks = NebpPlusNetworks(encoder=None, affinity=None, false_alarm=partial(FalseAlarmNetwork,
                                                                                 inputs=["box", "class"]))
    tracker = MultiClassTracker({name: ClassParams() for name in TRACKING_CLASSES})
    enhancer = frame_hooks(networks, make_bev_source(None, None), frame, None, record=True)
    with torch.no_grad():
        tracker.step(frame.detections, frame.timestamp, frame.ego_xy, enhancer.hooks(TRACKING_CLASSES))
    assert enhancer.records
    for record in enhancer.records:
        det = record.context.detections
        as_float = {k: (v.float() if v is not None and v.is_floating_point() else v) for k, v in vars(det).items()}
        meas = networks.measurement_features(det.__class__(**as_float), class_name=record.class_name)
        torch.testing.assert_close(record.out.f_omega.float(), networks.false_alarm(meas), rtol=1e-5, atol=1e-6)


def _frame_losses_and_gradients(networks, bev, frames, patch_cache):
    """Track two frames with the hooks (autograd on); the sum of f_rho and f_omega of the second frame and
    the gradient of every parameter."""
    params = {name: ClassParams(num_particles=50) for name in TRACKING_CLASSES}
    tracker = MultiClassTracker(params)
    tracker.step(frames[0].detections, frames[0].timestamp, frames[0].ego_xy)
    enhancer = frame_hooks(networks, bev, frames[1], frames[0].sample_token, record=True,
                           patch_cache=patch_cache)
    tracker.step(frames[1].detections, frames[1].timestamp, frames[1].ego_xy, enhancer.hooks(TRACKING_CLASSES))
    assert any(r.context.pair_mask.any() for r in enhancer.records)
    loss = sum(r.out.f_rho.sum() + r.out.f_omega.sum() for r in enhancer.records)
    networks.zero_grad()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in networks.parameters() if p.grad is not None]


def test_cached_measurement_patches_give_the_losses_and_gradients_of_fresh_ones(tmp_path):
    config = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=3.0)
    root = ensure_dataset(config, tmp_path / "data")
    source = NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT))
    frames = source.frames(source.scene_tokens[0])[:2]
    bev = make_bev_source("synthetic", root)
    torch.manual_seed(0)
    networks = NebpPlusNetworks(encoder=partial(BevEncoder, patch_size=bev.patch_size))
    fresh = _frame_losses_and_gradients(networks, bev, frames, None)

    cache = PatchCache(bev)
    # A stale entry for the sample (patches of other points): must be rendered anew, not served.
    cache.patches(frames[1].sample_token, torch.zeros(3, 2))
    for _ in range(2):  # a miss that fills the cache, then a hit (a later epoch)
        loss, grads = _frame_losses_and_gradients(networks, bev, frames, cache)
        assert torch.equal(loss, fresh[0])
        assert len(grads) == len(fresh[1]) and all(torch.equal(a, b) for a, b in zip(grads, fresh[1]))
    assert list(cache._entries) == [frames[1].sample_token]


def test_patch_cache_keeps_at_most_max_bytes(tmp_path):
    config = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=2.0)
    root = ensure_dataset(config, tmp_path / "data")
    source = NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT))
    tokens = [f.sample_token for f in source.frames(source.scene_tokens[0])[:3]]
    bev = make_bev_source("synthetic", root)
    xy = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    one = sum(t.numel() * t.element_size() for t in (xy, *bev.patches(tokens[0], xy)))
    cache = PatchCache(bev, max_bytes=2 * one)
    for token in tokens:
        shape, heat = cache.patches(token, xy)
        expected = bev.patches(token, xy)
        assert torch.equal(shape, expected[0]) and torch.equal(heat, expected[1])
    assert list(cache._entries) == tokens[1:]
