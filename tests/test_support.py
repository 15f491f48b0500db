"""The temporal support of a detection (data/support.py): against a brute-force computation, on the loader's
frames, and through the code that carries detections to D_Far."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from nebp_lightning.bp.tracker import stack_detections
from nebp_lightning.data.frames import ClassDetections, Frame
from nebp_lightning.data.labels import label_detections
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.data.support import SUPPORT_MAX_DISTANCE, temporal_support, with_temporal_support
from nebp_lightning.nn.false_alarm import FalseAlarmNetwork
from nebp_lightning.data.synthetic import VAL_SPLIT, detections_path
from nebp_lightning.nn.features import MeasurementFeatures
from test_nuscenes_loader import SMALL, synthetic_root  # noqa: F401 (shared generated data root)

D = torch.float64


def detections(num: int, seed: int) -> ClassDetections:
    g = torch.Generator().manual_seed(seed)
    z = torch.cat([torch.rand(num, 2, generator=g, dtype=D) * 30.0, torch.randn(num, 2, generator=g, dtype=D) * 3.0], 1)
    return ClassDetections(z=z, size=torch.ones(num, 3, dtype=D), height=torch.zeros(num, dtype=D),
                           yaw=torch.zeros(num, dtype=D), score=torch.rand(num, generator=g, dtype=D))


def brute_force(dets: ClassDetections, previous: ClassDetections | None, dt: float) -> np.ndarray:
    out = np.tile([SUPPORT_MAX_DISTANCE, 0.0], (len(dets), 1))
    for j, (x, y) in enumerate(dets.z[:, :2].tolist()):
        best = math.inf
        for (px, py, vx, vy), score in zip(([] if previous is None else previous.z.tolist()),
                                           ([] if previous is None else previous.score.tolist())):
            d = math.hypot(x - (px + dt * vx), y - (py + dt * vy))
            if d < best:
                best, out[j] = d, (min(d, SUPPORT_MAX_DISTANCE), score if d <= SUPPORT_MAX_DISTANCE else 0.0)
    return out


@pytest.mark.parametrize("num, num_prev, dt", [(12, 9, 0.5), (5, 1, 0.5), (7, 0, 0.5), (0, 4, 0.5), (6, 6, 1.5)])
def test_temporal_support_matches_brute_force(num, num_prev, dt):
    dets, previous = detections(num, 0), detections(num_prev, 1)
    np.testing.assert_allclose(temporal_support(dets, previous, dt).numpy(), brute_force(dets, previous, dt))
    assert temporal_support(dets, previous, dt).shape == (num, 2)


def test_scene_start_has_no_support_and_frames_are_chained():
    a, b, c = detections(4, 0), detections(5, 1), detections(3, 2)
    frames = [Frame("s", f"t{k}", 0.5 * k, (0.0, 0.0), dets) for k, dets in
              enumerate([{"car": a}, {"car": b, "truck": c}, {"truck": a}])]
    out = with_temporal_support(frames)
    assert out[0].detections["car"].support.tolist() == [[SUPPORT_MAX_DISTANCE, 0.0]] * 4
    np.testing.assert_allclose(out[1].detections["car"].support.numpy(), brute_force(b, a, 0.5))
    assert out[1].detections["truck"].support.tolist() == [[SUPPORT_MAX_DISTANCE, 0.0]] * 3  # no truck before
    np.testing.assert_allclose(out[2].detections["truck"].support.numpy(), brute_force(a, c, 0.5))
    assert frames[1].detections["car"].support is None  # the input frames are left as they were


def test_loader_frames_carry_the_support(synthetic_root):
    """The loader's frames (after the input stage) against the brute force on the previous frame's boxes."""
    source = NuScenesSource(synthetic_root, SMALL.version, VAL_SPLIT, detections_path(synthetic_root, VAL_SPLIT))
    frames = source.frames(source.scene_tokens[0])
    checked = 0
    for before, frame in zip(frames, frames[1:]):
        for name, dets in frame.detections.items():
            previous = before.detections.get(name)
            np.testing.assert_allclose(dets.support.numpy(),
                                       brute_force(dets, previous, frame.timestamp - before.timestamp))
            checked += len(dets)
    assert checked > 50
    # On the synthetic world an object's detection is supported more often than a false alarm.
    support = torch.cat([d.support for f in frames for d in f.detections.values()])
    is_true = torch.cat([d.is_true for f in frames for d in f.detections.values()])
    assert support[is_true, 0].mean() < support[~is_true, 0].mean()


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
    """use_support: D_Far's last two input columns are d_j / SUPPORT_MAX_DISTANCE and s_j."""
    dets = with_temporal_support([Frame("s", "t0", 0.0, (0.0, 0.0), {"car": detections(6, 0)}),
                                  Frame("s", "t1", 0.5, (0.0, 0.0), {"car": detections(5, 1)})])[1].detections["car"]
    net = FalseAlarmNetwork(use_shape=False, use_heat=False, use_support=True, hidden=(8,)).double()
    assert net.inputs == ("box", "support") and net.net[0].in_features == 3 + 2
    meas = MeasurementFeatures.from_detections(dets)
    by_hand = torch.cat([dets.size, dets.support[:, :1] / SUPPORT_MAX_DISTANCE, dets.support[:, 1:]], dim=1)
    torch.testing.assert_close(net.logit(meas), net.net(by_hand).squeeze(1))
    with pytest.raises(ValueError, match="support is None"):
        net.logit(MeasurementFeatures.from_detections(detections(3, 0)))
    with pytest.raises(ValueError, match=r"support must have shape \[N, 2\]"):
        MeasurementFeatures(motion=dets.z, box=dets.size, support=dets.support[:, :1])
