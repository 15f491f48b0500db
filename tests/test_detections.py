"""Reading and validating a nuScenes detection-results JSON."""

import json
import math

import numpy as np
import pytest
import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.detections import DetectionsFormatError, load_detections


def _box(token, name="car", x=1.0, y=2.0, yaw=0.3, vx=0.5, vy=-1.5, score=0.8):
    return {
        "sample_token": token,
        "translation": [x, y, 0.9],
        "size": [1.9, 4.5, 1.6],
        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
        "velocity": [vx, vy],
        "detection_name": name,
        "detection_score": score,
        "attribute_name": "",
    }


def _write(tmp_path, results, name="detections.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"meta": {"use_lidar": True}, "results": results}))
    return path


def test_values_and_classes(tmp_path):
    path = _write(tmp_path, {
        "s1": [_box("s1"), _box("s1", "pedestrian", x=-3.0, yaw=-2.0, score=0.4), _box("s1", "barrier"),
               _box("s1", "traffic_cone"), _box("s1", "construction_vehicle")],
        "s2": [],
    })
    dets = load_detections(path)
    assert set(dets) == {"s1", "s2"}
    assert set(dets["s1"]) == set(TRACKING_CLASSES) == set(dets["s2"])
    car = dets["s1"]["car"]
    assert car.z.dtype == torch.float64
    assert car.z.tolist() == [[1.0, 2.0, 0.5, -1.5]]
    assert car.size.tolist() == [[1.9, 4.5, 1.6]]
    assert car.height.tolist() == [0.9]
    assert car.yaw.item() == pytest.approx(0.3)
    assert dets["s1"]["pedestrian"].yaw.item() == pytest.approx(-2.0)
    assert dets["s1"]["pedestrian"].score.tolist() == [0.4]
    # non-tracking detection classes are ignored, not errors
    assert sum(len(d) for d in dets["s1"].values()) == 2
    assert all(len(d) == 0 for d in dets["s2"].values())


def test_missing_field_names_file_sample_index_and_field(tmp_path):
    bad = _box("abc")
    del bad["velocity"]
    path = _write(tmp_path, {"abc": [_box("abc"), _box("abc"), _box("abc"), bad]})
    with pytest.raises(DetectionsFormatError, match=r"detections\.json: results\['abc'\]\[3\]\.velocity: missing"):
        load_detections(path)


@pytest.mark.parametrize("field,value", [("translation", [0.0, float("nan"), 0.0]),
                                         ("velocity", [float("inf"), 0.0]),
                                         ("detection_score", float("nan")),
                                         ("size", [1.0, float("-inf"), 1.0])])
def test_non_finite_values(tmp_path, field, value):
    bad = _box("s1")
    bad[field] = value
    path = tmp_path / "d.json"
    # json.dumps writes NaN/Infinity, which Python's json (and many detectors) produce and read
    path.write_text(json.dumps({"results": {"s1": [bad]}}))
    with pytest.raises(DetectionsFormatError, match=rf"d\.json: results\['s1'\]\[0\]\.{field}: not finite"):
        load_detections(path)


@pytest.mark.parametrize("field,value", [("velocity", [1.0, 2.0, 3.0]), ("rotation", "north"),
                                         ("detection_score", None), ("translation", [1.0, "2", 0.0])])
def test_wrong_shape_or_type(tmp_path, field, value):
    bad = _box("s1")
    bad[field] = value
    path = _write(tmp_path, {"s1": [bad]})
    with pytest.raises(DetectionsFormatError, match=rf"results\['s1'\]\[0\]\.{field}: expected"):
        load_detections(path)


def test_unknown_class(tmp_path):
    path = _write(tmp_path, {"s1": [_box("s1", "tank")]})
    with pytest.raises(DetectionsFormatError, match=r"results\['s1'\]\[0\]\.detection_name: 'tank' is not"):
        load_detections(path)


def test_sample_token_not_in_data_set(tmp_path):
    path = _write(tmp_path, {"s1": [_box("s1")], "zzz": []})
    assert set(load_detections(path, {"s1", "zzz", "other"})) == {"s1", "zzz"}
    with pytest.raises(DetectionsFormatError, match=r"detections\.json: results\['zzz'\]: sample token is not in"):
        load_detections(path, {"s1"})


def test_box_sample_token_must_match_key(tmp_path):
    path = _write(tmp_path, {"s1": [_box("s2")]})
    with pytest.raises(DetectionsFormatError, match=r"results\['s1'\]\[0\]\.sample_token: 's2' differs"):
        load_detections(path)


def test_malformed_json_names_file_and_position(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"results": {"s1": [\n  {"sample_token": "s1",, }]}}')
    with pytest.raises(DetectionsFormatError, match=r"broken\.json: not valid JSON: .* line 2 column"):
        load_detections(path)


def test_missing_results_and_missing_file(tmp_path):
    path = tmp_path / "meta_only.json"
    path.write_text('{"meta": {}}')
    with pytest.raises(DetectionsFormatError, match=r"meta_only\.json: results: missing"):
        load_detections(path)
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_detections(tmp_path / "nope.json")


@pytest.mark.parametrize("field,value,message", [
    ("detection_score", True, r"detection_score: expected a number, got True"),
    ("translation", [True, 1.0, 2.0], r"translation: expected a list of 3 numbers, got \[True, 1.0, 2.0\]"),
    ("detection_score", 1.7, r"detection_score: 1.7 is outside \[0, 1\]"),
    ("detection_score", -0.2, r"detection_score: -0.2 is outside \[0, 1\]"),
])
def test_booleans_and_out_of_range_scores_are_refused(tmp_path, field, value, message):
    bad = _box("s1")
    bad[field] = value
    path = _write(tmp_path, {"s1": [_box("s1"), bad]})
    with pytest.raises(DetectionsFormatError, match=rf"results\['s1'\]\[1\]\.{message}"):
        load_detections(path)


def test_percent_scores_are_named_as_such(tmp_path):
    path = _write(tmp_path, {"s1": [_box("s1", score=57.0), _box("s1", score=12.0)]})
    with pytest.raises(DetectionsFormatError, match=r"\[0\]\.detection_score: 57.0 is outside \[0, 1\].*percentages"):
        load_detections(path)


def test_huge_integers_and_deep_nesting_name_file_and_field(tmp_path):
    path = tmp_path / "huge.json"
    text = json.dumps({"results": {"s1": [_box("s1")]}}).replace('"translation": [1.0', '"translation": [1' + "0" * 400)
    path.write_text(text)
    with pytest.raises(DetectionsFormatError, match=r"huge\.json: results\['s1'\]\[0\]\.translation: not finite"):
        load_detections(path)
    deep = tmp_path / "deep.json"
    deep.write_text('{"results": {"s1": ' + "[" * 100000 + "]" * 100000 + "}}")
    with pytest.raises(DetectionsFormatError, match=r"deep\.json"):
        load_detections(deep)
    empty = tmp_path / "empty.json"
    empty.write_text("")
    with pytest.raises(DetectionsFormatError, match=r"empty\.json: not valid JSON: the file is empty"):
        load_detections(empty)


def test_large_file_round_trip(tmp_path):
    """500 boxes per sample, as a real detector writes them: every box arrives with its values."""
    rng = np.random.default_rng(0)
    results = {f"s{k}": [_box(f"s{k}", name=str(rng.choice(["car", "pedestrian", "barrier"])), x=float(x),
                              score=float(s)) for x, s in zip(rng.normal(0, 30, 500), rng.uniform(0, 1, 500))]
               for k in range(20)}
    dets = load_detections(_write(tmp_path, results))
    for token, boxes in results.items():
        for name in ("car", "pedestrian"):
            want = sorted((b["translation"][0], b["detection_score"]) for b in boxes if b["detection_name"] == name)
            got = sorted(zip(dets[token][name].z[:, 0].tolist(), dets[token][name].score.tolist()))
            assert got == want
