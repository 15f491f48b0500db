"""The temporal support of a detection (data/support.py), of its class and of the other classes: against a
brute-force computation, on the loader's frames, and through the code that carries detections to D_Far."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from nebp_lightning.bp.tracker import stack_detections
from nebp_lightning.data.frames import ClassDetections, Frame
from nebp_lightning.data.labels import label_detections
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.data.support import SUPPORT_FRAMES, SUPPORT_MAX_DISTANCE, with_temporal_support
from nebp_lightning.nn.false_alarm import FalseAlarmNetwork
from nebp_lightning.data.synthetic import VAL_SPLIT, detections_path
from nebp_lightning.nn.features import MeasurementFeatures
from devices import DEVICES, no_bare_constructors
from test_nuscenes_loader import SMALL, synthetic_root  # noqa: F401 (shared generated data root)

D = torch.float64


def detections(num: int, seed: int) -> ClassDetections:
    g = torch.Generator().manual_seed(seed)
    z = torch.cat([torch.rand(num, 2, generator=g, dtype=D) * 30.0, torch.randn(num, 2, generator=g, dtype=D) * 3.0], 1)
    return ClassDetections(z=z, size=torch.ones(num, 3, dtype=D), height=torch.zeros(num, dtype=D),
                           yaw=torch.zeros(num, dtype=D), score=torch.rand(num, generator=g, dtype=D))


def brute_force(dets: ClassDetections, previous: ClassDetections | None, dt: float,
                earlier: list[tuple[ClassDetections | None, float]] = ()) -> np.ndarray:
    """[J, 2] against `previous` dt seconds before and the (detections, seconds before) of `earlier`."""
    out = np.tile([SUPPORT_MAX_DISTANCE, 0.0], (len(dets), 1))
    for j, (x, y) in enumerate(dets.z[:, :2].tolist()):
        best = math.inf
        for boxes, before in [(previous, dt), *earlier]:
            for (px, py, vx, vy), score in zip(([] if boxes is None else boxes.z.tolist()),
                                               ([] if boxes is None else boxes.score.tolist())):
                d = math.hypot(x - (px + before * vx), y - (py + before * vy))
                if d < best:
                    best, out[j] = d, (min(d, SUPPORT_MAX_DISTANCE), score if d <= SUPPORT_MAX_DISTANCE else 0.0)
    return out


@pytest.mark.parametrize("num, num_prev, dt", [(12, 9, 0.5), (5, 1, 0.5), (7, 0, 0.5), (0, 4, 0.5), (6, 6, 1.5)])
def test_temporal_support_matches_brute_force(num, num_prev, dt):
    dets, previous = detections(num, 0), detections(num_prev, 1)
    frames = [Frame("s", "t0", 1.0, (0.0, 0.0), {"car": previous}),
              Frame("s", "t1", 1.0 + dt, (0.0, 0.0), {"car": dets})]
    support = with_temporal_support(frames)[1].detections["car"].support
    assert support.shape == (num, 4)
    np.testing.assert_allclose(support[:, :2].numpy(), brute_force(dets, previous, dt))
    np.testing.assert_allclose(support[:, 2:].numpy(), brute_force(dets, None, dt))  # no other class before


def union(*parts: ClassDetections) -> ClassDetections:
    fields = ("z", "size", "height", "yaw", "score")
    return ClassDetections(**{k: torch.cat([getattr(p, k) for p in parts]) for k in fields})


def brute_force_both(dets: ClassDetections, same: ClassDetections | None, other: ClassDetections | None,
                     dt: float) -> np.ndarray:
    """[J, 4]: the support against the class's previous boxes, then against the other classes'."""
    return np.concatenate([brute_force(dets, same, dt), brute_force(dets, other, dt)], axis=1)


def test_scene_start_has_no_support_and_frames_are_chained():
    a, b, c, e = detections(4, 0), detections(5, 1), detections(3, 2), detections(2, 3)
    frames = [Frame("s", f"t{k}", 0.5 * k, (0.0, 0.0), dets) for k, dets in
              enumerate([{"car": a}, {"car": b, "truck": c, "bus": e}, {"truck": a, "car": detections(0, 4)},
                         {"bus": b}])]
    out = with_temporal_support(frames, history=1)
    assert out[0].detections["car"].support.tolist() == [[SUPPORT_MAX_DISTANCE, 0.0] * 2] * 4
    np.testing.assert_allclose(out[1].detections["car"].support.numpy(), brute_force_both(b, a, None, 0.5))
    # no truck before: no support of the class, the cars' as the other classes'
    np.testing.assert_allclose(out[1].detections["truck"].support.numpy(), brute_force_both(c, None, a, 0.5))
    np.testing.assert_allclose(out[2].detections["truck"].support.numpy(), brute_force_both(a, c, union(b, e), 0.5))
    assert out[2].detections["car"].support.shape == (0, 4)
    np.testing.assert_allclose(out[3].detections["bus"].support.numpy(), brute_force_both(b, None, a, 0.5))
    assert frames[1].detections["car"].support is None  # the input frames are left as they were
    with pytest.raises(ValueError, match="history >= 1"):
        with_temporal_support(frames, history=0)


def test_support_looks_back_history_frames():
    """history = 3: the boxes of the three frames before, each moved by its own time to the frame."""
    a, b, c, e, g = (detections(n, seed) for n, seed in ((4, 0), (5, 1), (3, 2), (6, 3), (5, 4)))
    times = (0.0, 0.5, 1.0, 1.5, 2.5)
    frames = [Frame("s", f"t{k}", t, (0.0, 0.0), {"car": dets})
              for k, (t, dets) in enumerate(zip(times, (a, b, c, e, g)))]
    out = with_temporal_support(frames, history=3)
    np.testing.assert_allclose(out[2].detections["car"].support[:, :2].numpy(), brute_force(c, b, 0.5, [(a, 1.0)]))
    # frame 4 sees frames 1 to 3 (not frame 0), 1.0, 1.5 and 2.0 s before it
    np.testing.assert_allclose(out[4].detections["car"].support[:, :2].numpy(),
                               brute_force(g, e, 1.0, [(c, 1.5), (b, 2.0)]))
    assert not np.allclose(brute_force(g, e, 1.0, [(c, 1.5), (b, 2.0)]),
                           brute_force(g, e, 1.0, [(c, 1.5), (b, 2.0), (a, 2.5)]))  # frame 0 would change it


def test_loader_frames_carry_the_support(synthetic_root):
    """The loader's frames (after the input stage) against the brute force on the previous frame's boxes."""
    source = NuScenesSource(synthetic_root, SMALL.version, VAL_SPLIT, detections_path(synthetic_root, VAL_SPLIT))
    frames = source.frames(source.scene_tokens[0])
    checked = 0
    for k, frame in enumerate(frames):
        earlier = [(f, frame.timestamp - f.timestamp) for f in frames[max(0, k - SUPPORT_FRAMES):k]]
        for name, dets in frame.detections.items():
            same = [(f.detections.get(name), dt) for f, dt in earlier]
            other = [(union(*others), dt) for f, dt in earlier
                     if (others := [d for n, d in f.detections.items() if n != name])]
            expected = np.concatenate([brute_force(dets, None, 0.0, same), brute_force(dets, None, 0.0, other)], 1)
            np.testing.assert_allclose(dets.support.numpy(), expected)
            checked += len(dets)
    assert checked > 50
    # On the synthetic world an object's detection is supported more often than a false alarm.
    support = torch.cat([d.support for f in frames for d in f.detections.values()])
    is_true = torch.cat([d.is_true for f in frames for d in f.detections.values()])
    assert support[is_true, 0].mean() < support[~is_true, 0].mean()
    assert (support[:, 2] < support[:, 0]).any()  # some boxes continue another class's boxes


def test_support_travels_with_the_detections():
    dets = with_temporal_support([Frame("s", "t0", 0.0, (0.0, 0.0), {"car": detections(3, 0)}),
                                  Frame("s", "t1", 0.5, (0.0, 0.0), {"car": detections(4, 1)})])[1].detections["car"]
    assert torch.equal(dets.select(torch.tensor([2, 0])).support, dets.support[[2, 0]])
    assert torch.equal(dets.select(torch.tensor([True, False, True, False])).support, dets.support[[0, 2]])
    assert torch.equal(label_detections(dets, [], "car").support, dets.support)
    assert dets.to("cpu", torch.float32).support.dtype == torch.float32
    other = dataclasses.replace(dets, support=dets.support + 1.0)
    stacked, rows = stack_detections([dets, None, other], str, D, torch.device("cpu"))
    assert torch.equal(stacked.support, torch.cat([dets.support, other.support])) and rows.tolist() == [0] * 4 + [2] * 4
    assert stack_detections([dets, detections(2, 5)], str, D, torch.device("cpu"))[0].support is None


def test_false_alarm_network_support_input():
    """use_support: D_Far's last two input columns are d_j / SUPPORT_MAX_DISTANCE and s_j of the class; with
    use_cross_support, two more of the other classes."""
    dets = with_temporal_support([Frame("s", "t0", 0.0, (0.0, 0.0), {"car": detections(6, 0)}),
                                  Frame("s", "t1", 0.5, (0.0, 0.0), {"car": detections(5, 1)})])[1].detections["car"]
    net = FalseAlarmNetwork(use_shape=False, use_heat=False, use_support=True, hidden=(8,)).double()
    assert net.inputs == ("box", "support") and net.net[0].in_features == 3 + 2
    meas = MeasurementFeatures.from_detections(dets)
    by_hand = torch.cat([dets.size, dets.support[:, :1] / SUPPORT_MAX_DISTANCE, dets.support[:, 1:2]], dim=1)
    torch.testing.assert_close(net.logit(meas), net.net(by_hand).squeeze(1))
    both = FalseAlarmNetwork(use_shape=False, use_heat=False, use_support=True, use_cross_support=True,
                             hidden=(8,)).double()
    assert both.inputs == ("box", "support", "cross_support") and both.net[0].in_features == 3 + 4
    by_hand = torch.cat([dets.size, dets.support / dets.support.new_tensor([SUPPORT_MAX_DISTANCE, 1.0] * 2)], dim=1)
    torch.testing.assert_close(both.logit(meas), both.net(by_hand).squeeze(1))
    with pytest.raises(ValueError, match="support is None"):
        net.logit(MeasurementFeatures.from_detections(detections(3, 0)))
    with pytest.raises(ValueError, match=r"support must have shape \[N, 4\]"):
        MeasurementFeatures(motion=dets.z, box=dets.size, support=dets.support[:, :1])


@pytest.mark.parametrize("device", DEVICES)
def test_support_is_computed_on_the_detections_device(device):
    frames = [Frame("s", f"t{k}", 0.5 * k, (0.0, 0.0), {"car": detections(4 + k, k).to(device),
                                                         "bus": detections(k, 9 + k).to(device)}) for k in range(3)]
    with no_bare_constructors():
        out = with_temporal_support(frames)
    for frame, cpu in zip(out, with_temporal_support([dataclasses.replace(f, detections={
            n: d.to("cpu") for n, d in f.detections.items()}) for f in frames])):
        for name, dets in frame.detections.items():
            assert dets.support.device.type == device
            torch.testing.assert_close(dets.support.cpu(), cpu.detections[name].support)
