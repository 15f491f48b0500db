"""scripts/false_alarm_kinds.py: every false box of a tracking class gets one kind by the documented rules, the
files without a kind drop exactly its boxes, and the whole run on the embedded validation split."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "false_alarm_kinds.py"


@pytest.fixture(scope="module")
def kinds_script():
    spec = importlib.util.spec_from_file_location("false_alarm_kinds", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _box(name, x, y, score=0.5):
    return {"detection_name": name, "translation": [x, y, 0.0], "detection_score": score}


def test_each_rule_by_hand(kinds_script):
    annotations = {"a": [("car", np.array([0.0, 0.0])), ("car", np.array([20.0, 0.0])),
                         ("pedestrian", np.array([40.0, 0.0]))],
                   "b": [("car", np.array([0.0, 0.0]))]}
    results = {"a": [_box("car", 0.5, 0.0),        # true: 0.5 m from the first car
                     _box("car", 3.0, 0.0),        # duplicate: 3 m from a car that has a matched box
                     _box("car", 23.0, 0.0),       # displaced: 3 m from the second car, which has none
                     _box("car", 40.5, 0.0),       # confused: 0.5 m from a pedestrian
                     _box("car", 70.0, 0.0),       # persistent: a false car within 2 m in sample b
                     _box("car", 90.0, 0.0),       # clutter
                     _box("barrier", 90.0, 0.0)],  # not a tracking class: left alone
               "b": [_box("car", 70.0, 1.0)]}       # clutter in b, persistent with a's box
    kinds = kinds_script.classify(results, annotations, {"a": ["b"], "b": ["a"]})
    assert kinds["a"] == [None, "duplicate", "displaced", "confused", "persistent", "clutter", None]
    assert kinds["b"] == ["persistent"]
    assert [b["translation"][0] for b in kinds_script.without(results, kinds, "duplicate")["a"]] == \
        [0.5, 23.0, 40.5, 70.0, 90.0, 90.0]
    assert [b["translation"][0] for b in kinds_script.without(results, kinds, "all")["a"]] == [0.5, 90.0]
    counts = kinds_script.summary(results, kinds)
    assert counts["true"]["boxes"] == 1 and counts["persistent"]["boxes"] == 2 and counts["clutter"]["boxes"] == 1


def test_on_the_embedded_validation_split(kinds_script, data_cache, tmp_path):
    from nebp_lightning.data.synthetic import detections_path, ensure_dataset

    root = ensure_dataset()
    source = detections_path(root, "synth_val")
    assert kinds_script.main(["--dataroot", str(root), "--version", "v1.0-synthetic", "--detections", str(source),
                              "--out", str(tmp_path)]) == 0
    counts = json.loads((tmp_path / "kinds.json").read_text())
    original = json.loads(source.read_text())["results"]
    total = sum(len(boxes) for boxes in original.values())
    false = sum(counts[k]["boxes"] for k in kinds_script.KINDS)
    assert counts["true"]["boxes"] > 0 and false > 0
    for kind in kinds_script.KINDS + ("all",):
        written = json.loads((tmp_path / f"{source.stem}_without_{kind}.json").read_text())
        assert set(written["results"]) == set(original)
        removed = total - sum(len(boxes) for boxes in written["results"].values())
        assert removed == (false if kind == "all" else counts[kind]["boxes"])
    # every box of a tracking class is true or of one kind
    tracking = sum(1 for boxes in original.values() for b in boxes
                   if b["detection_name"] in kinds_script.TRACKING_CLASSES)
    assert counts["true"]["boxes"] + false == tracking


def test_a_file_without_results_is_named(kinds_script, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"meta": {}}))
    assert kinds_script.main(["--dataroot", str(tmp_path), "--version", "v", "--detections", str(bad),
                              "--out", str(tmp_path / "out")]) == 2
    assert "bad.json" in capsys.readouterr().err and not (tmp_path / "out").exists()
