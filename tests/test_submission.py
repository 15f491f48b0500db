"""The tracking submission: box validation, 500-box cap, atomic write, round trip."""

import json
import math
from dataclasses import replace

import pytest

from nebp_lightning.eval import (
    DEFAULT_META,
    MAX_BOXES_PER_SAMPLE,
    SubmissionError,
    TrackBox,
    TrackingSubmission,
    load_submission,
    yaw_to_quaternion,
)


def box(sample_token="s0", tracking_id="7", score=0.5, **changes):
    base = TrackBox(
        sample_token=sample_token,
        translation=(1.0, 2.0, 0.5),
        size=(1.9, 4.5, 1.6),
        rotation=yaw_to_quaternion(0.3),
        velocity=(2.0, -1.0),
        tracking_id=tracking_id,
        tracking_name="car",
        tracking_score=score,
    )
    return replace(base, **changes)


def test_yaw_to_quaternion_rotates_about_z():
    w, x, y, z = yaw_to_quaternion(1.2)
    # Rotation matrix entry R[1, 0] = 2 (x y + w z) = sin(yaw), R[0, 0] = 1 - 2 (y^2 + z^2) = cos(yaw).
    assert 2 * (x * y + w * z) == pytest.approx(math.sin(1.2))
    assert 1 - 2 * (y * y + z * z) == pytest.approx(math.cos(1.2))
    assert w * w + x * x + y * y + z * z == pytest.approx(1.0)


def test_round_trip_keeps_every_sample_and_box(tmp_path):
    submission = TrackingSubmission(["s0", "s1", "s2"])
    boxes = [box("s0", "1", 0.25), box("s0", "2", 0.75), box("s2", "1", 1.0)]
    submission.add(boxes)
    path = submission.write(tmp_path / "tracking_results.json")
    content = json.loads(path.read_text())
    assert content["meta"] == DEFAULT_META
    assert set(content["results"]) == {"s0", "s1", "s2"}
    assert content["results"]["s1"] == []
    assert all(type(entry["tracking_score"]) is float for entry in content["results"]["s2"])
    loaded = load_submission(path)
    assert loaded.meta == DEFAULT_META
    assert loaded.results == {"s0": boxes[:2], "s1": [], "s2": boxes[2:]}


def test_the_devkit_reads_the_written_file(tmp_path):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.tracking.data_classes import TrackingBox

    submission = TrackingSubmission(["s0", "s1"])
    submission.add([box("s0", "1", 1.0), box("s1", "1", 0.0)])  # 1.0 and 0.0 must still be floats
    path = submission.write(tmp_path / "results.json")
    config_factory("tracking_nips_2019")  # registers the tracking class names the devkit checks against
    predictions, meta = load_prediction(str(path), MAX_BOXES_PER_SAMPLE, TrackingBox)
    assert meta == DEFAULT_META
    assert predictions["s0"][0].tracking_id == "1"
    assert predictions["s0"][0].translation == (1.0, 2.0, 0.5)


def test_a_crowded_sample_keeps_its_500_highest_scores(tmp_path):
    submission = TrackingSubmission(["s0"])
    scores = [((k * 37) % 600) / 600 for k in range(600)]
    submission.add([box("s0", str(k), score) for k, score in enumerate(scores)])
    with pytest.warns(UserWarning, match="keeping the 500 highest"):
        path = submission.write(tmp_path / "results.json")
    kept = json.loads(path.read_text())["results"]["s0"]
    assert len(kept) == MAX_BOXES_PER_SAMPLE
    assert sorted(entry["tracking_score"] for entry in kept) == sorted(scores)[-MAX_BOXES_PER_SAMPLE:]


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"translation": (float("nan"), 0.0, 0.0)}, "translation"),
        ({"velocity": (0.0, float("inf"))}, "velocity"),
        ({"size": (1.0, 2.0)}, "size"),
        ({"tracking_name": "traffic_cone"}, "tracking_name"),
        ({"tracking_score": 1.5}, "tracking_score"),
        ({"tracking_score": float("nan")}, "tracking_score"),
        ({"tracking_id": ""}, "tracking_id"),
        ({"sample_token": "elsewhere"}, "sample_token"),
    ],
)
def test_bad_boxes_are_rejected_naming_the_field(changes, field):
    submission = TrackingSubmission(["s0"])
    with pytest.raises(SubmissionError, match=field):
        submission.add([box(**changes)])
    assert submission.num_boxes() == 0


def test_a_failed_write_leaves_the_previous_file_and_no_temporary(tmp_path):
    path = tmp_path / "results.json"
    good = TrackingSubmission(["s0"])
    good.add([box()])
    good.write(path)
    before = path.read_bytes()
    broken = TrackingSubmission(["s0"])
    broken.results["s0"].append(replace(box(), tracking_score=float("nan")))  # bypasses add()'s validation
    with pytest.raises(ValueError):
        broken.write(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_load_rejects_bad_files_naming_file_and_field(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_submission(tmp_path / "missing.json")
    no_results = tmp_path / "no_results.json"
    no_results.write_text(json.dumps({"meta": DEFAULT_META}))
    with pytest.raises(SubmissionError, match="no_results.json.*results"):
        load_submission(no_results)
    entry = box().serialize()
    del entry["tracking_id"]
    missing_field = tmp_path / "missing_field.json"
    missing_field.write_text(json.dumps({"meta": DEFAULT_META, "results": {"s0": [entry]}}))
    with pytest.raises(SubmissionError, match=r"missing_field.json.*s0.*tracking_id"):
        load_submission(missing_field)
    wrong_key = tmp_path / "wrong_key.json"
    wrong_key.write_text(json.dumps({"meta": DEFAULT_META, "results": {"s1": [box("s0").serialize()]}}))
    with pytest.raises(SubmissionError, match="sample_token"):
        load_submission(wrong_key)
    nan_score = tmp_path / "nan_score.json"
    nan_score.write_text(json.dumps({"meta": DEFAULT_META, "results": {"s0": [box(score=float("nan")).serialize()]}}))
    with pytest.raises(SubmissionError, match="tracking_score"):
        load_submission(nan_score)


def test_a_configured_meta_is_written_and_read_by_the_devkit(tmp_path):
    """eval.meta (submission_meta): the flags given over the LiDAR-only default, in the file as the devkit reads
    it; another key or a value that is not a boolean is refused naming it."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.tracking.data_classes import TrackingBox

    from nebp_lightning.errors import ConfigError
    from nebp_lightning.eval.submission import submission_meta

    meta = submission_meta({"use_camera": True, "use_lidar": False, "use_external": True})
    assert meta == {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": True}
    assert submission_meta(None) == submission_meta({}) == DEFAULT_META
    path = TrackingSubmission(["s0"], meta).write(tmp_path / "results.json")
    config_factory("tracking_nips_2019")
    assert load_prediction(str(path), MAX_BOXES_PER_SAMPLE, TrackingBox)[1] == meta
    assert load_submission(path).meta == meta
    with pytest.raises(ConfigError, match="eval.meta.use_sonar: not a submission meta flag; the flags are use_camera"):
        submission_meta({"use_sonar": True, "use_camera": True})
    with pytest.raises(ConfigError, match="eval.meta.use_map='yes': must be true or false"):
        submission_meta({"use_map": "yes"})
