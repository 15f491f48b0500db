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


def test_the_devkit_shows_its_progress_per_class_and_threshold_and_keeps_its_metrics(nusc, data_root, tmp_path,
                                                                                      perfect_boxes, capsys):
    """progress=true: a bar over the devkit's passes (the threshold search and each threshold, 41 per class, a
    class without ground truth counted whole), each class's time in the run's log; the same metrics and files."""
    import logging

    from nuscenes.eval.tracking.algo import TrackingEvaluation

    rnd = random.Random(3)
    boxes = [replace(box, tracking_score=rnd.uniform(0.1, 1.0)) for box in perfect_boxes if rnd.random() < 0.8]
    submission = TrackingSubmission([sample["token"] for sample in nusc.sample])
    submission.add(boxes)
    path = submission.write(tmp_path / "results.json")
    quiet = evaluate_tracking(path, data_root, VERSION, VAL_SPLIT, tmp_path / "quiet")
    assert capsys.readouterr().err == ""
    methods = (TrackingEvaluation.accumulate, TrackingEvaluation.accumulate_threshold)
    run_log = logging.FileHandler(tmp_path / "eval.log")
    logging.getLogger().addHandler(run_log)
    try:
        shown = evaluate_tracking(path, data_root, VERSION, VAL_SPLIT, tmp_path / "shown", progress=True)
    finally:
        logging.getLogger().removeHandler(run_log)
        run_log.close()
    err = capsys.readouterr().err
    assert "devkit TrackingEval:   0%|" in err and "| 287/287 [" in err and "class truck" in err, err
    lines = (tmp_path / "eval.log").read_text().splitlines()
    classes = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")
    assert [line.split(" (")[0] for line in lines] == [f"devkit TrackingEval: class {name}" for name in classes]
    assert lines[-1].startswith("devkit TrackingEval: class truck (7 of 7) in ")
    assert (TrackingEvaluation.accumulate, TrackingEvaluation.accumulate_threshold) == methods  # restored
    assert shown == quiet and 0.0 < quiet["amota"] < 1.0
    for name in ("metrics_summary.json", "metrics_details.json"):
        written = [json.loads((tmp_path / run / name).read_text()) for run in ("quiet", "shown")]
        for summary in written:
            summary.pop("eval_time", None)
        assert written[0] == written[1], name
