"""The nuScenes loader on a small generated synthetic data root: frames, ground truth, labels, bad input."""

import json
import math
import shutil

import numpy as np
import pytest

from nebp_lightning.data.classes import TRACKING_CLASSES, tracking_class_of_category
from nebp_lightning.data.detections import DetectionsFormatError
from nebp_lightning.data.labels import annotation_gate
from nebp_lightning.data.nuscenes import NuScenesFormatError, NuScenesSource
from nebp_lightning.data.synthetic import TRAIN_SPLIT, VAL_SPLIT, SyntheticConfig, detections_path, ensure_dataset

# Shared by test_estimate.py and test_datamodule.py (same config and path: generated once per session).
# Outliers and phantoms off: the estimator test compares with the base detector model's formulas.
SMALL = SyntheticConfig(num_train_scenes=6, num_val_scenes=2, num_test_scenes=1, scene_seconds=20.0,
                        outlier_prob=0.0, phantoms_per_scene=0.0)


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    return ensure_dataset(SMALL, tmp_path_factory.getbasetemp() / "synthetic-small")


@pytest.fixture(scope="module")
def val_source(synthetic_root):
    return NuScenesSource(synthetic_root, SMALL.version, VAL_SPLIT, detections_path(synthetic_root, VAL_SPLIT))


def test_split_scenes_and_sample_tokens(synthetic_root, val_source):
    splits = json.loads((synthetic_root / SMALL.version / "splits.json").read_text())
    nusc = val_source.nusc
    assert [nusc.get("scene", s)["name"] for s in val_source.scene_tokens] == splits[VAL_SPLIT]
    tokens = val_source.sample_tokens()
    expected = {s["token"] for s in nusc.sample if s["scene_token"] in set(val_source.scene_tokens)}
    assert len(tokens) == len(expected) == SMALL.num_val_scenes * SMALL.num_frames
    assert set(tokens) == expected
    assert val_source.has_annotations


def test_frames_detections_and_ego(synthetic_root, val_source):
    nusc = val_source.nusc
    raw = json.loads(detections_path(synthetic_root, VAL_SPLIT).read_text())["results"]
    scene = val_source.scene_tokens[1]
    frames = val_source.frames(scene)
    assert frames is val_source.frames(scene)  # cached
    assert [f.sample_token for f in frames] == val_source.scene_sample_tokens(scene)
    assert all(b.timestamp - a.timestamp == pytest.approx(SMALL.frame_interval) for a, b in zip(frames, frames[1:]))
    saw_non_tracking = saw_outside = False
    for frame in frames:
        sample = nusc.get("sample", frame.sample_token)
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        assert frame.ego_xy == pytest.approx(pose["translation"][:2])
        assert frame.timestamp == pytest.approx(sample["timestamp"] / 1e6)
        assert set(frame.detections) == set(TRACKING_CLASSES)
        for name in TRACKING_CLASSES:
            boxes = [b for b in raw[frame.sample_token] if b["detection_name"] == name]
            inside = [b for b in boxes
                      if max(abs(b["translation"][k] - frame.ego_xy[k]) for k in (0, 1)) <= val_source.roi_half_width]
            saw_outside |= len(inside) < len(boxes)
            got = frame.detections[name]
            expected = sorted((b["translation"][0], b["translation"][1], *b["velocity"], b["detection_score"])
                              for b in inside)
            rows = sorted(tuple(r) for r in np.column_stack([got.z.numpy(), got.score.numpy()]).tolist())
            assert np.array_equal(np.array(rows).reshape(-1, 5), np.array(expected).reshape(-1, 5))
        saw_non_tracking |= any(b["detection_name"] in ("barrier", "traffic_cone") for b in raw[frame.sample_token])
    assert saw_non_tracking and saw_outside  # the data does contain boxes that had to be dropped


def test_ground_truth_and_labels(val_source):
    nusc = val_source.nusc
    scene = val_source.scene_tokens[0]
    index_of_token = {}
    num_labelled = 0
    for frame in val_source.frames(scene):
        expected = []
        for ann_token in nusc.get("sample", frame.sample_token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            cat = nusc.get("category", nusc.get("instance", ann["instance_token"])["category_token"])["name"]
            if tracking_class_of_category(cat) and ann["num_lidar_pts"] + ann["num_radar_pts"] > 0:
                expected.append((ann, ann_token))
        assert len(frame.ground_truth) == len(expected)
        for box, (ann, ann_token) in zip(frame.ground_truth, expected):
            # instance indices are stable across the scene: one index per instance token
            assert index_of_token.setdefault(ann["instance_token"], box.instance) == box.instance
            assert box.xy == pytest.approx(ann["translation"][:2])
            v = nusc.box_velocity(ann_token)[:2]
            assert np.allclose(box.velocity, v, equal_nan=True)
        assert len(set(index_of_token.values())) == len(index_of_token)
        for name, dets in frame.detections.items():
            gt = {b.instance: b for b in frame.ground_truth if b.tracking_name == name}
            assert dets.is_true.tolist() == (dets.gt_instance >= 0).tolist()
            matched = [int(i) for i in dets.gt_instance if i >= 0]
            assert len(matched) == len(set(matched))  # one-to-one
            for j, i in enumerate(dets.gt_instance.tolist()):
                if i >= 0:
                    b = gt[i]
                    gate = annotation_gate([b.size])[0]
                    assert math.dist(dets.z[j, :2].tolist(), b.xy) <= gate
            num_labelled += len(matched)
    assert num_labelled > 50


def test_without_detections(synthetic_root):
    source = NuScenesSource(synthetic_root, SMALL.version, VAL_SPLIT, None)
    frame = source.frames(source.scene_tokens[0])[0]
    assert all(len(d) == 0 for d in frame.detections.values())
    assert frame.ground_truth


@pytest.fixture
def copied_root(synthetic_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synthetic_root, root)
    return root


def test_missing_table_is_named(copied_root):
    (copied_root / SMALL.version / "sample_annotation.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"sample_annotation\.json is missing"):
        NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, None)


def test_missing_root_and_version(tmp_path, synthetic_root):
    with pytest.raises(FileNotFoundError, match="data root .*nowhere"):
        NuScenesSource(tmp_path / "nowhere", SMALL.version, VAL_SPLIT, None)
    with pytest.raises(FileNotFoundError, match="v9.9"):
        NuScenesSource(synthetic_root, "v9.9", VAL_SPLIT, None)


def test_unknown_split_lists_available(synthetic_root):
    with pytest.raises(NuScenesFormatError, match=r"split 'nope' does not exist.*'mini_val'.*'synth_train'"):
        NuScenesSource(synthetic_root, SMALL.version, "nope", None)


def test_split_with_no_scene_of_the_data_set(synthetic_root):
    with pytest.raises(NuScenesFormatError, match=r"split 'mini_val': none of its 2 scenes is in .*scene\.json"):
        NuScenesSource(synthetic_root, SMALL.version, "mini_val", None)


def _edit_detections(root, edit):
    path = detections_path(root, VAL_SPLIT)
    data = json.loads(path.read_text())
    edit(data["results"])
    path.write_text(json.dumps(data))
    return path


def test_detections_with_unknown_sample_token(copied_root):
    path = _edit_detections(copied_root, lambda r: r.setdefault("not-a-sample", []))
    with pytest.raises(DetectionsFormatError, match=r"val\.json: results\['not-a-sample'\]: sample token is not"):
        NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, path)


def test_detections_with_unknown_class_and_nan(copied_root):
    token = None

    def rename(results):
        nonlocal token
        token = next(t for t, boxes in results.items() if boxes)
        results[token][0]["detection_name"] = "unicorn"

    path = _edit_detections(copied_root, rename)
    with pytest.raises(DetectionsFormatError, match=rf"results\['{token}'\]\[0\]\.detection_name: 'unicorn'"):
        NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, path)

    def nan_velocity(results):
        results[token][0]["detection_name"] = "car"
        results[token][0]["velocity"] = [float("nan"), 0.0]

    _edit_detections(copied_root, nan_velocity)
    with pytest.raises(DetectionsFormatError, match=rf"results\['{token}'\]\[0\]\.velocity: not finite"):
        NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, path)


def test_detections_missing_a_sample_of_the_split(copied_root):
    source = NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, None)
    dropped = source.scene_sample_tokens(source.scene_tokens[0])[3]
    path = _edit_detections(copied_root, lambda r: r.pop(dropped))
    source = NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, path)
    with pytest.raises(NuScenesFormatError, match=rf"val\.json: results: sample token '{dropped}' of split"):
        source.frames(source.scene_tokens[0])


def test_bad_roi(synthetic_root):
    with pytest.raises(ValueError, match="roi_half_width"):
        NuScenesSource(synthetic_root, SMALL.version, TRAIN_SPLIT, None, roi_half_width=0.0)


def test_split_without_annotations_has_no_labels(copied_root):
    from nebp_lightning.data.estimate import estimate_class_params

    (copied_root / SMALL.version / "sample_annotation.json").write_text("[]")  # like the official test split
    source = NuScenesSource(copied_root, SMALL.version, VAL_SPLIT, detections_path(copied_root, VAL_SPLIT))
    assert not source.has_annotations
    frame = source.frames(source.scene_tokens[0])[0]
    assert frame.ground_truth == []
    assert sum(len(d) for d in frame.detections.values()) > 0
    assert all(d.is_true is None and d.gt_instance is None for d in frame.detections.values())
    with pytest.raises(ValueError, match="has no annotations; parameters cannot be estimated"):
        estimate_class_params(source)
