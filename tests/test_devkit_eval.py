"""The devkit wrapper on a small synthetic data root: perfect, degraded and empty submissions."""

import json
import random
from dataclasses import replace

import pytest

from nebp_lightning.data.classes import tracking_class_of_category
from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, generate
from nebp_lightning.eval import DevkitEvaluationError, TrackBox, TrackingSubmission, evaluate_tracking

CONFIG = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=8.0,
                         objects_per_scene=15)
VERSION = CONFIG.version


@pytest.fixture(scope="session")
def data_root(tmp_path_factory):
    root = generate(tmp_path_factory.mktemp("synthetic"), CONFIG)
    # Also an official split name redefined by splits.json, as a user's data set may do.
    splits_path = root / VERSION / "splits.json"
    splits = json.loads(splits_path.read_text())
    splits_path.write_text(json.dumps({**splits, "val": splits[VAL_SPLIT]}))
    return root


@pytest.fixture(scope="session")
def nusc(data_root):
    from nuscenes import NuScenes

    return NuScenes(version=VERSION, dataroot=str(data_root), verbose=False)


@pytest.fixture(scope="session")
def perfect_boxes(nusc):
    """Ground truth as tracks: instance token as id, a different score per track in [0.3, 1]."""
    rnd = random.Random(1)
    score = {instance["token"]: rnd.uniform(0.3, 1.0) for instance in nusc.instance}
    boxes = []
    for annotation in nusc.sample_annotation:
        name = tracking_class_of_category(annotation["category_name"])
        if name is None or annotation["num_lidar_pts"] + annotation["num_radar_pts"] == 0:
            continue
        boxes.append(TrackBox(annotation["sample_token"], tuple(annotation["translation"]), tuple(annotation["size"]),
                              tuple(annotation["rotation"]), (0.0, 0.0), annotation["instance_token"], name,
                              score[annotation["instance_token"]]))
    return boxes


def evaluate(nusc, data_root, tmp_path, boxes, name="results", split=VAL_SPLIT):
    submission = TrackingSubmission([sample["token"] for sample in nusc.sample])
    submission.add(boxes)
    path = submission.write(tmp_path / f"{name}.json")
    return evaluate_tracking(path, data_root, VERSION, split, tmp_path / name)


def test_generated_root_loads_with_the_devkit(nusc):
    assert len(nusc.scene) == 1
    assert len(nusc.sample) == 16
    assert all("LIDAR_TOP" in sample["data"] for sample in nusc.sample)


def test_perfect_submission_scores_amota_one(nusc, data_root, tmp_path, perfect_boxes):
    assert len({box.tracking_score for box in perfect_boxes}) > 10
    metrics = evaluate(nusc, data_root, tmp_path, perfect_boxes)
    assert metrics["amota"] == pytest.approx(1.0, abs=1e-6)
    assert metrics["recall"] == pytest.approx(1.0, abs=1e-6)
    assert metrics["mota"] == pytest.approx(1.0, abs=1e-6)
    assert metrics["amotp"] == pytest.approx(0.0, abs=1e-6)
    assert metrics["ids"] == 0
    present = {box.tracking_name for box in perfect_boxes}
    assert 0 < len(present) < 7
    assert set(metrics["per_class"]) == present  # classes absent from the ground truth are left out
    assert all(values["amota"] == pytest.approx(1.0, abs=1e-6) for values in metrics["per_class"].values())
    summary = json.loads((tmp_path / "results" / "metrics_summary.json").read_text())
    assert summary["amota"] == pytest.approx(metrics["amota"])
    assert summary["evaluator"] == "devkit"


def test_an_official_split_name_redefined_by_splits_json_is_evaluated_on_its_scenes(
    nusc, data_root, tmp_path, perfect_boxes
):
    metrics = evaluate(nusc, data_root, tmp_path, perfect_boxes, "official_name", split="val")
    assert metrics["amota"] == pytest.approx(1.0, abs=1e-6)


def test_degraded_submissions_score_less(nusc, data_root, tmp_path, perfect_boxes):
    rnd = random.Random(2)
    jittered = [
        replace(box, translation=(box.translation[0] + 3.0, box.translation[1], box.translation[2]))
        if rnd.random() < 0.3 else box
        for box in perfect_boxes
    ]
    metrics = evaluate(nusc, data_root, tmp_path, jittered, "jittered")
    assert metrics["amota"] < 0.9
    assert metrics["recall"] < 1.0

    # An id switch half way through every track.
    samples = sorted(nusc.sample, key=lambda sample: sample["timestamp"])
    late = {sample["token"] for sample in samples[len(samples) // 2:]}
    switched = [replace(box, tracking_id=box.tracking_id + "-b") if box.sample_token in late else box
                for box in perfect_boxes]
    metrics = evaluate(nusc, data_root, tmp_path, switched, "switched")
    assert metrics["ids"] > 0
    assert metrics["amota"] < 1.0 - 1e-3


def test_a_submission_without_boxes_scores_zero_and_still_writes_the_summary(nusc, data_root, tmp_path):
    with pytest.warns(UserWarning, match="no box"):
        metrics = evaluate(nusc, data_root, tmp_path, [], "empty")
    assert (metrics["amota"], metrics["recall"], metrics["ids"]) == (0.0, 0.0, 0)
    assert metrics["amotp"] == pytest.approx(2.0)
    summary = json.loads((tmp_path / "empty" / "metrics_summary.json").read_text())
    assert summary["amota"] == 0.0


def test_bad_inputs_get_clear_errors(nusc, data_root, tmp_path, perfect_boxes):
    with pytest.raises(FileNotFoundError, match="missing.json"):
        evaluate_tracking(tmp_path / "missing.json", data_root, VERSION, VAL_SPLIT, tmp_path / "out")
    samples = sorted(nusc.sample, key=lambda sample: sample["timestamp"])
    submission = TrackingSubmission([sample["token"] for sample in samples[:-1]])  # one sample short
    submission.add([box for box in perfect_boxes if box.sample_token != samples[-1]["token"]])
    path = submission.write(tmp_path / "short.json")
    with pytest.raises(FileNotFoundError, match="v9.9"):
        evaluate_tracking(path, data_root, "v9.9", VAL_SPLIT, tmp_path / "out")
    with pytest.raises(DevkitEvaluationError, match="short.json"):
        evaluate_tracking(path, data_root, VERSION, VAL_SPLIT, tmp_path / "out")
