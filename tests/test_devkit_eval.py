"""The devkit wrapper on a small generated data root: perfect, degraded and empty submissions."""

import json
import random
from dataclasses import replace

import pytest

from nebp_lightning.data.classes import tracking_class_of_category
from nebp_lightning.eval import DevkitEvaluationError, TrackBox, TrackingSubmission, evaluate_tracking

VERSION = "v0.0-tiny"
SPLIT = "val"  # an official split name redefined by splits.json, as the synthetic data set does
CATEGORIES = ("vehicle.car", "human.pedestrian.adult", "vehicle.truck")


def build_data_root(root, scenes=1, frames=12, objects=15, seed=0):
    """The 13 tables the devkit opens, with only the fields it reads (nuscenes-format.md)."""
    rnd = random.Random(seed)
    tables = {name: [] for name in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log",
                                    "map", "sample", "sample_annotation", "sample_data", "scene", "sensor",
                                    "visibility")}
    tables["sensor"].append({"token": "lidar", "channel": "LIDAR_TOP", "modality": "lidar"})
    tables["calibrated_sensor"].append({"token": "cs", "sensor_token": "lidar", "translation": [0, 0, 1.8],
                                        "rotation": [1, 0, 0, 0]})
    tables["category"] += [{"token": f"cat{c}", "name": name} for c, name in enumerate(CATEGORIES)]
    tables["log"].append({"token": "log"})
    tables["map"].append({"token": "map", "log_tokens": ["log"], "filename": "maps/empty.png"})
    for s in range(scenes):
        scene = f"scene-{s}"
        samples = [f"{scene}-sample-{k}" for k in range(frames)]
        moving = []
        for o in range(objects):
            instance = f"{scene}-instance-{o}"
            tables["instance"].append({"token": instance, "category_token": f"cat{o % len(CATEGORIES)}"})
            moving.append((instance, rnd.uniform(-30, 30), rnd.uniform(-30, 30), rnd.uniform(-2, 2), rnd.uniform(-2, 2)))
        for k, sample in enumerate(samples):
            timestamp = 10**15 + s * 10**9 + k * 500_000
            tables["sample"].append({"token": sample, "timestamp": timestamp, "scene_token": scene,
                                     "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k + 1 < frames else ""})
            tables["ego_pose"].append({"token": f"{sample}-ego", "translation": [k, 0.0, 0.0], "rotation": [1, 0, 0, 0]})
            tables["sample_data"].append({"token": f"{sample}-lidar", "sample_token": sample, "is_key_frame": True,
                                          "calibrated_sensor_token": "cs", "ego_pose_token": f"{sample}-ego"})
            for o, (instance, x, y, vx, vy) in enumerate(moving):
                tables["sample_annotation"].append({
                    "token": f"{instance}-{k}", "sample_token": sample, "instance_token": instance,
                    "translation": [x + 0.5 * vx * k, y + 0.5 * vy * k, 1.0], "size": [2.0, 4.5, 1.6],
                    "rotation": [1, 0, 0, 0], "prev": f"{instance}-{k - 1}" if k else "",
                    "next": f"{instance}-{k + 1}" if k + 1 < frames else "",
                    # every object is occluded (no points) at some frames: it is then not ground truth
                    "num_lidar_pts": 0 if (k + o) % 5 == 0 else 12, "num_radar_pts": 0, "attribute_tokens": []})
        tables["scene"].append({"token": scene, "name": scene, "first_sample_token": samples[0],
                                "last_sample_token": samples[-1]})
    (root / VERSION).mkdir(parents=True)
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows))
    (root / VERSION / "splits.json").write_text(json.dumps({SPLIT: [f"scene-{s}" for s in range(scenes)]}))
    (root / "maps").mkdir()
    (root / "maps" / "empty.png").write_bytes(b"")
    return root


@pytest.fixture(scope="session")
def data_root(tmp_path_factory):
    return build_data_root(tmp_path_factory.mktemp("nuscenes"))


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


def evaluate(nusc, data_root, tmp_path, boxes, name="results"):
    submission = TrackingSubmission([sample["token"] for sample in nusc.sample])
    submission.add(boxes)
    path = submission.write(tmp_path / f"{name}.json")
    return evaluate_tracking(path, data_root, VERSION, SPLIT, tmp_path / name)


def test_generated_root_loads_with_the_devkit(nusc):
    assert len(nusc.scene) == 1
    assert len(nusc.sample) == 12
    assert all("LIDAR_TOP" in sample["data"] for sample in nusc.sample)


def test_perfect_submission_scores_amota_one(nusc, data_root, tmp_path, perfect_boxes):
    assert len({box.tracking_score for box in perfect_boxes}) == 15
    metrics = evaluate(nusc, data_root, tmp_path, perfect_boxes)
    assert metrics["amota"] == pytest.approx(1.0, abs=1e-6)
    assert metrics["recall"] == pytest.approx(1.0, abs=1e-6)
    assert metrics["mota"] == pytest.approx(1.0, abs=1e-6)
    assert metrics["amotp"] == pytest.approx(0.0, abs=1e-6)
    assert metrics["ids"] == 0
    assert set(metrics["per_class"]) == {"car", "pedestrian", "truck"}  # absent classes are left out
    assert all(values["amota"] == pytest.approx(1.0, abs=1e-6) for values in metrics["per_class"].values())
    summary = json.loads((tmp_path / "results" / "metrics_summary.json").read_text())
    assert summary["amota"] == pytest.approx(metrics["amota"])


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
    late = {sample["token"] for sample in nusc.sample if int(sample["token"].rsplit("-", 1)[1]) >= 6}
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
        evaluate_tracking(tmp_path / "missing.json", data_root, VERSION, SPLIT, tmp_path / "out")
    submission = TrackingSubmission([sample["token"] for sample in nusc.sample[:-1]])  # one sample short
    submission.add([box for box in perfect_boxes if box.sample_token != nusc.sample[-1]["token"]])
    path = submission.write(tmp_path / "short.json")
    with pytest.raises(FileNotFoundError, match="v9.9"):
        evaluate_tracking(path, data_root, "v9.9", SPLIT, tmp_path / "out")
    with pytest.raises(DevkitEvaluationError, match="short.json"):
        evaluate_tracking(path, data_root, VERSION, SPLIT, tmp_path / "out")
