"""The greedy nearest-neighbour baseline on hand-built frames with exact expected ids and scores."""

import math

import pytest
import torch

from nebp_lightning.baselines import GreedyTracker
from nebp_lightning.data.frames import ClassDetections, Frame

DT = 0.5


def detections(rows):
    """rows: (x, y, vx, vy, score) tuples."""
    rows = torch.tensor(rows, dtype=torch.float64).reshape(-1, 5)
    found = ClassDetections.from_z(rows[:, :4])
    found.score = rows[:, 4].clone()
    return found


def frame(k, scene="scene-a", **per_class):
    return Frame(
        scene_token=scene,
        sample_token=f"{scene}-{k}",
        timestamp=k * DT,
        ego_xy=(0.0, 0.0),
        detections={name: detections(rows) for name, rows in per_class.items()},
    )


def by_id(boxes):
    return {box.tracking_id: box for box in boxes}


def test_two_crossing_objects_keep_their_ids():
    # A moves +x, B moves -x, 0.6 m apart in y: they pass each other between two frames, when each
    # detection lies nearer the other's last position; only the prediction x += v dt keeps the ids.
    tracker = GreedyTracker()
    for k in range(5):
        a = (-3.0 + 2.0 * k, 0.3, 4.0, 0.0, 0.9)
        b = (3.0 - 2.0 * k, -0.3, -4.0, 0.0, 0.8)
        boxes = by_id(tracker.step(frame(k, car=[a, b])))
        assert set(boxes) == {"0", "1"}
        assert boxes["0"].translation[:2] == pytest.approx(a[:2])
        assert boxes["1"].translation[:2] == pytest.approx(b[:2])
        assert boxes["0"].tracking_score == pytest.approx(0.9)


def test_higher_score_detection_takes_the_track_first():
    tracker = GreedyTracker()
    tracker.step(frame(0, car=[(0.0, 0.0, 0.0, 0.0, 0.7)]))
    # The nearer detection has the lower score: greedy-by-score gives the track to the farther one.
    boxes = by_id(tracker.step(frame(1, car=[(0.5, 0.0, 0.0, 0.0, 0.6), (1.5, 0.0, 0.0, 0.0, 0.9)])))
    assert boxes["0"].translation[0] == pytest.approx(1.5)
    assert boxes["1"].translation[0] == pytest.approx(0.5)


def test_missed_detection_coasts_at_a_decayed_score_then_reconnects():
    tracker = GreedyTracker(max_age=3, coast_decay=0.5)
    tracker.step(frame(0, car=[(0.0, 0.0, 2.0, 0.0, 0.8)]))
    coasting = tracker.step(frame(1, car=[]))
    assert [box.tracking_id for box in coasting] == ["0"]
    assert coasting[0].translation[0] == pytest.approx(1.0)  # predicted: x + vx dt
    assert coasting[0].tracking_score == pytest.approx(0.4)
    second_miss = tracker.step(frame(2, car=[]))
    assert second_miss[0].translation[0] == pytest.approx(2.0)
    assert second_miss[0].tracking_score == pytest.approx(0.2)
    back = tracker.step(frame(3, car=[(3.1, 0.0, 2.0, 0.0, 0.7)]))
    assert [(box.tracking_id, box.tracking_score) for box in back] == [("0", pytest.approx(0.7))]


def test_track_dies_after_max_age_misses():
    tracker = GreedyTracker(max_age=1, coast_decay=0.5)
    tracker.step(frame(0, car=[(0.0, 0.0, 0.0, 0.0, 0.8)]))
    assert [box.tracking_id for box in tracker.step(frame(1, car=[]))] == ["0"]
    assert tracker.step(frame(2, car=[])) == []
    assert [box.tracking_id for box in tracker.step(frame(3, car=[(0.0, 0.0, 0.0, 0.0, 0.8)]))] == ["1"]


def test_without_coasting_only_matched_boxes_are_submitted():
    tracker = GreedyTracker(max_age=3, coast_decay=0.0)
    tracker.step(frame(0, car=[(0.0, 0.0, 0.0, 0.0, 0.8)]))
    assert tracker.step(frame(1, car=[])) == []
    assert [box.tracking_id for box in tracker.step(frame(2, car=[(0.2, 0.0, 0.0, 0.0, 0.8)]))] == ["0"]


def test_clutter_detection_starts_a_short_track_and_does_not_steal_the_object():
    tracker = GreedyTracker(max_age=2, coast_decay=0.5)
    ids = []
    for k in range(6):
        rows = [(1.0 * k, 0.0, 2.0, 0.0, 0.9)]
        if k == 2:
            rows.append((20.0, 20.0, 0.0, 0.0, 0.3))  # clutter, far beyond the car threshold
        ids.append(sorted(box.tracking_id for box in tracker.step(frame(k, car=rows))))
    # The clutter track "1" coasts for max_age = 2 frames, then is gone.
    assert ids == [["0"], ["0"], ["0", "1"], ["0", "1"], ["0", "1"], ["0"]]


def test_distance_threshold_depends_on_the_class():
    # 1.5 m from the prediction: within the car threshold (4 m), beyond the pedestrian one (1 m).
    tracker = GreedyTracker()
    first = by_id(tracker.step(frame(0, car=[(0.0, 0.0, 0.0, 0.0, 0.9)], pedestrian=[(10.0, 0.0, 0.0, 0.0, 0.9)])))
    assert {box.tracking_name for box in first.values()} == {"car", "pedestrian"}
    boxes = tracker.step(frame(1, car=[(1.5, 0.0, 0.0, 0.0, 0.9)], pedestrian=[(11.5, 0.0, 0.0, 0.0, 0.9)]))
    matched = {(box.tracking_name, box.tracking_id) for box in boxes if box.tracking_score == pytest.approx(0.9)}
    car_id = next(i for i, box in first.items() if box.tracking_name == "car")
    pedestrian_id = next(i for i, box in first.items() if box.tracking_name == "pedestrian")
    assert ("car", car_id) in matched
    assert ("pedestrian", pedestrian_id) not in matched
    assert ("pedestrian", "2") in matched


def test_a_new_scene_drops_the_old_tracks_and_reset_restarts_ids():
    tracker = GreedyTracker()
    tracker.step(frame(0, car=[(0.0, 0.0, 0.0, 0.0, 0.9)]))
    boxes = tracker.step(frame(1, scene="scene-b", car=[(0.0, 0.0, 0.0, 0.0, 0.9)]))
    assert [box.tracking_id for box in boxes] == ["1"]
    tracker.reset()
    assert [box.tracking_id for box in tracker.step(frame(0, car=[(0.0, 0.0, 0.0, 0.0, 0.9)]))] == ["0"]


def test_box_carries_the_detection_geometry():
    found = detections([(3.0, 4.0, 1.0, -1.0, 0.6)])
    found.size = torch.tensor([[1.9, 4.4, 1.5]], dtype=torch.float64)
    found.height = torch.tensor([0.8], dtype=torch.float64)
    found.yaw = torch.tensor([math.pi / 2], dtype=torch.float64)
    (box,) = GreedyTracker().step(Frame("s", "t0", 0.0, (0.0, 0.0), {"truck": found}))
    assert box.translation == pytest.approx((3.0, 4.0, 0.8))
    assert box.size == pytest.approx((1.9, 4.4, 1.5))
    assert box.velocity == pytest.approx((1.0, -1.0))
    assert box.rotation == pytest.approx((math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)))
    assert (box.sample_token, box.tracking_name) == ("t0", "truck")


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="coast_decay"):
        GreedyTracker(coast_decay=1.5)
    tracker = GreedyTracker()
    tracker.step(frame(2, car=[]))
    with pytest.raises(ValueError, match="back in time"):
        tracker.step(frame(1, car=[]))
    with pytest.raises(KeyError, match="traffic_cone"):
        tracker.step(frame(3, traffic_cone=[]))
