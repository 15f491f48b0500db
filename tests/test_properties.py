"""Property-based tests (hypothesis, few examples each): the detection loader on random valid and invalid
boxes, the tracker step on random frames (empty, one box, 500 boxes, duplicates, huge coordinates: never a NaN
in a message), the submission writer, and the atomic writer under a fault."""

import json
import math
import os
import signal
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from nebp_lightning.atomic import atomic_open, write_atomic
from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianMultiClassTracker
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.detections import DetectionsFormatError, load_detections
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.eval.submission import (SubmissionError, TrackBox, TrackingSubmission, load_submission,
                                            yaw_to_quaternion)

FEW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
positive = st.floats(0.01, 30.0)
probability = st.floats(0.0, 1.0)


@st.composite
def detection_box(draw, token):
    return {"sample_token": token, "translation": [draw(finite), draw(finite), draw(finite)],
            "size": [draw(positive), draw(positive), draw(positive)],
            "rotation": list(yaw_to_quaternion(draw(st.floats(-4.0, 4.0)))), "velocity": [draw(finite), draw(finite)],
            "detection_name": draw(st.sampled_from([*TRACKING_CLASSES, "barrier", "traffic_cone"])),
            "detection_score": draw(probability), "attribute_name": ""}


samples = st.dictionaries(st.text("abcdef0123456789", min_size=1, max_size=8), st.integers(0, 6), min_size=1,
                          max_size=4)


@FEW
@given(counts=samples, data=st.data())
def test_valid_detection_files_load_every_tracked_box(tmp_path, counts, data):
    results = {token: [data.draw(detection_box(token)) for _ in range(n)] for token, n in counts.items()}
    path = tmp_path / "valid.json"
    path.write_text(json.dumps({"meta": {}, "results": results}))
    loaded = load_detections(path)
    assert set(loaded) == set(results)
    for token, boxes in results.items():
        for name in TRACKING_CLASSES:
            want = sorted((b["translation"][0], b["velocity"][1], b["detection_score"]) for b in boxes
                          if b["detection_name"] == name)
            dets = loaded[token][name]
            assert sorted(zip(dets.z[:, 0].tolist(), dets.z[:, 3].tolist(), dets.score.tolist())) == want


BAD_VALUES = {  # field: values that must be refused
    "translation": [[1.0, 2.0], [1.0, "2", 0.0], [True, 1.0, 2.0], [float("nan"), 0.0, 0.0], "x", None],
    "size": [[1.0, float("inf"), 1.0], [1.0, 1.0], {"w": 1}],
    "velocity": [[float("-inf"), 0.0], [0.0], [False, 0.0]],
    "rotation": [[1.0, 0.0, 0.0], "north"],
    "detection_score": [True, "0.5", None, float("nan"), 1.5, -0.1, [0.5]],
    "detection_name": ["tank", 3, None],
}


@FEW
@given(count=st.integers(1, 5), data=st.data())
def test_an_invalid_box_is_named_by_file_sample_index_and_field(tmp_path, count, data):
    boxes = [data.draw(detection_box("s1")) for _ in range(count)]
    index = data.draw(st.integers(0, count - 1))
    field = data.draw(st.sampled_from(sorted(BAD_VALUES)))
    if data.draw(st.booleans()):
        boxes[index][field] = data.draw(st.sampled_from(BAD_VALUES[field]))
    else:
        del boxes[index][field]
    path = tmp_path / "invalid.json"
    path.write_text(json.dumps({"meta": {}, "results": {"s1": boxes}}))
    with pytest.raises(DetectionsFormatError) as error:
        load_detections(path)
    message = str(error.value)
    assert str(path) in message and "results['s1']" in message
    if not (field == "detection_score" and "percent" in message):
        assert f"[{index}].{field}" in message, message


def measurements(count: int, scale: float, duplicated: bool, seed: int) -> torch.Tensor:
    """[count, 4] measurements (x, y, vx, vy), positions in [-scale, scale]; duplicated: groups of 10 copies."""
    rng = np.random.default_rng(seed)
    z = np.concatenate([rng.uniform(-scale, scale, (count, 2)), rng.normal(0.0, 5.0, (count, 2))], 1)
    if duplicated and count:
        z = np.repeat(z[:max(1, count // 10)], 10, axis=0)[:count]
    return torch.as_tensor(z, dtype=torch.float64)


# none, one, a few, 500 boxes; duplicated boxes; positions up to 1e7 m
frame = st.builds(measurements, st.sampled_from([0, 1, 2, 30, 500]), st.sampled_from([1.0, 50.0, 1e4, 1e7]),
                  st.booleans(), st.integers(0, 2**32 - 1))
EXTREMES = [measurements(0, 1.0, False, 0), measurements(1, 1.0, False, 1), measurements(500, 50.0, False, 2),
            measurements(500, 50.0, True, 3), measurements(30, 1e7, False, 4)]


@settings(max_examples=12, deadline=None)
@example(frames=EXTREMES, backend="particle", batched=False)
@example(frames=EXTREMES, backend="gaussian", batched=True)
@given(frames=st.lists(frame, min_size=1, max_size=3), backend=st.sampled_from(["particle", "gaussian"]),
       batched=st.booleans())
def test_tracker_steps_never_produce_a_nan_message_or_state(frames, backend, batched):
    make = MultiClassTracker if backend == "particle" else GaussianMultiClassTracker
    tracker = make({"car": ClassParams(num_particles=100)}, seed=0)
    seen = []

    def identity(context):  # the enhancement hook sees every message of the step
        seen.append((context.messages.beta, context.xi))
        return context.messages.beta, context.xi

    for k, z in enumerate(frames):
        detections = {"car": ClassDetections.from_z(z)}
        out = tracker.step(detections, 0.5 * k, None, None if batched else {"car": identity})["car"]
        for name in ("state", "existence"):
            assert not torch.isnan(getattr(out, name)).any(), f"{name} of frame {k}"
        assert bool(((out.existence >= 0) & (out.existence <= 1)).all())
        association = tracker.trackers["car"].last_association if not batched else None
        if association is not None and association.numel():
            assert not torch.isnan(association).any()
            assert torch.allclose(association.sum(1), torch.ones(len(association), dtype=association.dtype))
    for beta, xi in seen:
        assert not torch.isnan(beta).any() and not torch.isnan(xi).any()


@st.composite
def track_box(draw, tokens):
    return TrackBox(sample_token=draw(st.sampled_from(tokens)), translation=(draw(finite), draw(finite), draw(finite)),
                    size=(draw(positive), draw(positive), draw(positive)),
                    rotation=tuple(draw(st.floats(-1.0, 1.0)) for _ in range(4)),
                    velocity=(draw(finite), draw(finite)),
                    tracking_id=draw(st.text("xyz-0123", min_size=1, max_size=6)),
                    tracking_name=draw(st.sampled_from(TRACKING_CLASSES)), tracking_score=draw(probability))


@FEW
@given(data=st.data(), tokens=st.lists(st.text("abc123", min_size=1, max_size=5), min_size=1, max_size=4,
                                       unique=True))
def test_submissions_round_trip_and_bad_boxes_never_reach_the_file(tmp_path, data, tokens):
    boxes = data.draw(st.lists(track_box(tokens), max_size=30))
    submission = TrackingSubmission(tokens)
    submission.add(boxes)
    path = submission.write(tmp_path / "tracking_results.json")
    loaded = load_submission(path)
    assert loaded.results == {token: [b for b in boxes if b.sample_token == token] for token in tokens}

    bad = data.draw(st.sampled_from([{"translation": (math.nan, 0.0, 0.0)}, {"tracking_score": 1.5},
                                     {"tracking_name": "tank"}, {"sample_token": "not-in-split"},
                                     {"velocity": (math.inf, 0.0)}]))
    with pytest.raises(SubmissionError):
        submission.add([replace(data.draw(track_box(tokens)), **bad)])
    broken = replace(data.draw(track_box(tokens)), sample_token=tokens[0], translation=(0.0, math.nan, 0.0))
    submission.results[tokens[0]].append(broken)
    with pytest.raises(SubmissionError, match="translation must be finite"):
        submission.write(path)  # a box made invalid after add: refused before anything is written
    assert load_submission(path).results == loaded.results  # the earlier file stays whole


def test_a_fault_while_writing_leaves_the_earlier_file_whole_and_no_partial_file(tmp_path):
    path = write_atomic(tmp_path / "metrics_summary.json", json.dumps({"amota": 0.9}))
    with pytest.raises(OSError, match="disk full"):
        with atomic_open(path) as file:
            file.write(b'{"amota": 0.')
            raise OSError("disk full")  # the fault: the write stops half-way
    assert json.loads(path.read_text()) == {"amota": 0.9}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics_summary.json"]


def test_a_kill_while_writing_leaves_the_earlier_file_whole(tmp_path):
    path = write_atomic(tmp_path / "tracking_results.json", json.dumps({"results": {}}))
    pid = os.fork()
    if pid == 0:  # the child writes half a file and is killed
        try:
            with atomic_open(path) as file:
                file.write(b'{"results": {"s1": [')
                file.flush()
                os.kill(os.getpid(), signal.SIGKILL)
        finally:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status)
    assert json.loads(path.read_text()) == {"results": {}}
    (leftover,) = [p.name for p in tmp_path.iterdir() if p != path]  # the killed write's hidden temporary
    assert leftover.startswith(".tracking_results.json.") and leftover.endswith(".tmp")
