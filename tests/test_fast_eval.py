"""The fast evaluator (eval/fast/) and the devkit speed-ups give the stock devkit's metrics, on every field of
metrics_summary.json and metrics_details.json, for submissions that exercise every rule of the evaluation."""

import json
import math
import random
import shutil
from dataclasses import replace

import numpy as np
import pytest

from nebp_lightning.data.classes import tracking_class_of_category
from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, detections_path, generate
from nebp_lightning.eval import TrackBox, TrackingSubmission, evaluate_tracking
from nebp_lightning.eval.fast import center_distances, evaluate_fast

# Two scenes (per-scene accumulators, ids repeated across scenes); no bus at all (a class absent from the
# ground truth, NaN in the summary).
CONFIG = SyntheticConfig(num_train_scenes=0, num_val_scenes=2, scene_seconds=5.0, objects_per_scene=10,
                         class_mix={"bicycle": 0.1, "bus": 0.0, "car": 0.45, "motorcycle": 0.05, "pedestrian": 0.25,
                                    "trailer": 0.05, "truck": 0.1})
VERSION = CONFIG.version
TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return generate(tmp_path_factory.mktemp("fast_eval_data"), CONFIG)


@pytest.fixture(scope="module")
def source(data_root):
    from nebp_lightning.data.nuscenes import NuScenesSource

    return NuScenesSource(data_root, VERSION, VAL_SPLIT, detections_path(data_root, VAL_SPLIT))


@pytest.fixture(scope="module")
def gappy_root(data_root, tmp_path_factory):
    """The same data with every annotation of the first 3 and last 2 samples of each scene without points:
    those frames have no ground truth after the devkit's filter (and lie outside every interpolated span)."""
    root = tmp_path_factory.mktemp("fast_eval_gappy") / "root"
    shutil.copytree(data_root, root)
    tables = root / VERSION
    samples = json.loads((tables / "sample.json").read_text())
    by_scene = {}
    for sample in sorted(samples, key=lambda s: s["timestamp"]):
        by_scene.setdefault(sample["scene_token"], []).append(sample["token"])
    emptied = {token for tokens in by_scene.values() for token in tokens[:3] + tokens[-2:]}
    annotations = json.loads((tables / "sample_annotation.json").read_text())
    for annotation in annotations:
        if annotation["sample_token"] in emptied:
            annotation["num_lidar_pts"] = annotation["num_radar_pts"] = 0
    (tables / "sample_annotation.json").write_text(json.dumps(annotations))
    return root


def tracked(source, tracker_step):
    submission = TrackingSubmission(source.sample_tokens())
    for scene in source.scene_tokens:
        for frame in source.frames(scene):
            submission.add(tracker_step(scene, frame))
    return submission


def greedy_boxes(source):
    from nebp_lightning.baselines.greedy import GreedyTracker

    tracker = GreedyTracker()
    current = [None]

    def step(scene, frame):
        if current[0] != scene:
            tracker.reset()
            current[0] = scene
        return tracker.step(frame)

    return [box for boxes in tracked(source, step).results.values() for box in boxes]


def bp_boxes(source):
    from nebp_lightning.bp.params import ClassParams
    from nebp_lightning.data.classes import TRACKING_CLASSES
    from nebp_lightning.tracking import make_tracker, track_scenes

    tracker = make_tracker({"backend": "gaussian"}, {name: ClassParams() for name in TRACKING_CLASSES})
    submission = TrackingSubmission(source.sample_tokens())
    track_scenes([(s, source.frames(s)) for s in source.scene_tokens], tracker, submission, progress=False)
    return [box for boxes in submission.results.values() for box in boxes]


def ground_truth_boxes(source, keep_empty=False):
    """Ground truth as tracks (instance token ids, a random score per track); keep_empty keeps the boxes the
    devkit drops from the ground truth (no lidar / radar point)."""
    nusc = source.nusc
    rnd = random.Random(3)
    score = {instance["token"]: rnd.uniform(0.2, 1.0) for instance in nusc.instance}
    boxes = []
    for token in source.sample_tokens():
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = tracking_class_of_category(ann["category_name"])
            if name is None or (not keep_empty and ann["num_lidar_pts"] + ann["num_radar_pts"] == 0):
                continue
            boxes.append(TrackBox(token, tuple(ann["translation"]), tuple(ann["size"]), tuple(ann["rotation"]),
                                  (0.0, 0.0), ann["instance_token"], name, score[ann["instance_token"]]))
    return boxes


def random_score_boxes(source):
    """Greedy tracks with a random score per box, 30 % of the boxes jittered by up to 2.5 m, the boxes of 2 in
    every 5 frames dropped (two-frame gaps the devkit interpolates) and ids that repeat in both scenes."""
    rnd = random.Random(5)
    order = {token: k for k, token in enumerate(source.sample_tokens())}
    out = []
    for box in greedy_boxes(source):
        if order[box.sample_token] % 5 in (2, 3):
            continue
        x, y, z = box.translation
        if rnd.random() < 0.3:
            x, y = x + rnd.uniform(-2.5, 2.5), y + rnd.uniform(-2.5, 2.5)
        out.append(replace(box, translation=(x, y, z), tracking_score=rnd.random(),
                           tracking_id=f"t{int(box.tracking_id) % 40}"))
    return out


def swapped_boxes(source):
    """Ground truth whose ids swap between pairs of objects of a class half way through each scene, and one id
    that changes class in the middle of its track."""
    boxes = ground_truth_boxes(source, keep_empty=True)  # the devkit drops the boxes without points from the truth
    nusc = source.nusc
    late = set()
    for scene in source.scene_tokens:
        tokens = source.scene_sample_tokens(scene)
        late |= set(tokens[len(tokens) // 2:])
    partner = {}
    for name in {box.tracking_name for box in boxes}:
        ids = sorted({box.tracking_id for box in boxes if box.tracking_name == name})
        for a, b in zip(ids[0::2], ids[1::2]):
            partner[a], partner[b] = b, a
    first = boxes[0].tracking_id
    out = []
    for box in boxes:
        tracking_id = partner.get(box.tracking_id, box.tracking_id) if box.sample_token in late else box.tracking_id
        name = box.tracking_name
        if box.tracking_id == first and box.sample_token in late:
            name = "truck" if name != "truck" else "car"
        out.append(replace(box, tracking_id=tracking_id, tracking_name=name))
    assert nusc is not None and len(partner) >= 4
    return out


def write(boxes, sample_tokens, path):
    submission = TrackingSubmission(sample_tokens)
    submission.add(boxes)
    return submission.write(path)


def flat(content, prefix=""):
    """{dotted key: number or None} of a JSON summary (lists indexed)."""
    out = {}
    items = content.items() if isinstance(content, dict) else enumerate(content)
    for key, value in items:
        name = f"{prefix}{key}"
        if isinstance(value, (dict, list)):
            out.update(flat(value, name + "."))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = float(value)
        else:
            out[name] = value
    return out


def assert_same_metrics(got: dict, expected: dict, ignore=("eval_time", "evaluator")):
    got, expected = flat(got), flat(expected)
    assert set(got) - set(ignore) == set(expected) - set(ignore)
    for key, want in expected.items():
        if key in ignore:
            continue
        have = got[key]
        if isinstance(want, float):
            assert isinstance(have, float), key
            if math.isnan(want):
                assert math.isnan(have), f"{key}: {have} != NaN"
            else:
                assert have == pytest.approx(want, abs=TOLERANCE, rel=0), f"{key}: {have} != {want}"
        else:
            assert have == want, key


def compare_with_devkit(result, root, out, split=VAL_SPLIT, nusc=None, stock=False):
    """The devkit (with its speed-ups unless stock; test_devkit_speedups_* hold them to the originals) and the
    fast evaluator on one submission: both summaries and both details."""
    devkit = evaluate_tracking(result, root, VERSION, split, out / "devkit", speedups=not stock)
    fast = evaluate_tracking(result, root, VERSION, split, out / "fast", fast=True, nusc=nusc)
    for name in ("metrics_summary.json", "metrics_details.json"):
        assert_same_metrics(json.loads((out / "fast" / name).read_text()),
                            json.loads((out / "devkit" / name).read_text()))
    assert json.loads((out / "devkit" / "metrics_summary.json").read_text())["evaluator"] == "devkit"
    assert json.loads((out / "fast" / "metrics_summary.json").read_text())["evaluator"] == "fast"
    assert fast == devkit or all(
        fast[k] == pytest.approx(devkit[k], abs=TOLERANCE) for k in ("amota", "amotp", "mota", "ids", "recall"))
    return json.loads((out / "devkit" / "metrics_summary.json").read_text())


CASES = {
    "greedy": greedy_boxes,
    "bp": bp_boxes,
    "perfect": ground_truth_boxes,
    "random_scores": random_score_boxes,
    "identity_swaps": swapped_boxes,
    "no_car_track": lambda source: [box for box in greedy_boxes(source) if box.tracking_name != "car"],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_fast_evaluator_gives_the_devkit_metrics(case, source, data_root, tmp_path):
    result = write(CASES[case](source), source.sample_tokens(), tmp_path / "results.json")
    summary = compare_with_devkit(result, data_root, tmp_path, nusc=source.nusc, stock=case == "greedy")
    assert math.isnan(summary["label_metrics"]["amota"]["bus"])  # absent from the ground truth
    if case == "perfect":
        assert summary["amota"] == pytest.approx(1.0)
    if case == "identity_swaps":
        assert summary["ids"] > 0 and summary["frag"] >= 0
    if case == "no_car_track":
        assert summary["label_metrics"]["amota"]["car"] == 0.0 and math.isnan(summary["label_metrics"]["fp"]["car"])


def test_empty_submission_and_frames_without_ground_truth(source, gappy_root, tmp_path):
    result = write([], source.sample_tokens(), tmp_path / "empty.json")
    with pytest.warns(UserWarning, match="no box"):  # the devkit's path evaluates a stand-in
        summary = compare_with_devkit(result, gappy_root, tmp_path / "empty")
    assert summary["amota"] == 0.0 and summary["amotp"] == 2.0
    result = write(greedy_boxes(source), source.sample_tokens(), tmp_path / "greedy.json")
    summary = compare_with_devkit(result, gappy_root, tmp_path / "gappy")
    assert summary["faf"] > 0


def test_an_official_split_name_redefined_by_splits_json(source, data_root, tmp_path):
    """Evaluated on the scenes splits.json gives it, as the devkit wrapper arranges it (compared with the
    custom name, which test_fast_evaluator_gives_the_devkit_metrics holds to the devkit)."""
    root = tmp_path / "root"
    shutil.copytree(data_root, root, symlinks=True)
    splits_path = root / VERSION / "splits.json"
    splits = json.loads(splits_path.read_text())
    splits_path.write_text(json.dumps({**splits, "val": splits[VAL_SPLIT]}))
    result = write(random_score_boxes(source), source.sample_tokens(), tmp_path / "results.json")
    assert_same_metrics(evaluate_fast(result, root, VERSION, "val", tmp_path / "official"),
                        evaluate_fast(result, data_root, VERSION, VAL_SPLIT, tmp_path / "custom"))


def event_tables(seed=0, scenes=4):
    """motmetrics accumulators of random frames (ids reused, misses, switches, fragmentations)."""
    from nuscenes.eval.tracking.mot import MOTAccumulatorCustom

    rng = np.random.default_rng(seed)
    accumulators = []
    for _ in range(scenes):
        accumulator, frame = MOTAccumulatorCustom(), 0
        for _ in range(int(rng.integers(0, 12))):
            n, m = int(rng.integers(0, 5)), int(rng.integers(0, 5))
            if n == 0 and m == 0:
                continue
            dist = rng.uniform(0.0, 3.0, (n, m))
            dist[dist >= 2.0] = np.nan
            accumulator.update([f"o{i}" for i in rng.permutation(6)[:n]], [f"h{j}" for j in rng.permutation(6)[:m]],
                               dist, frameid=frame)
            frame += 1
        accumulators.append(accumulator)
    return accumulators


def test_devkit_speedups_merge_the_same_event_table():
    from nuscenes.eval.tracking.mot import MOTAccumulatorCustom

    from nebp_lightning.eval.devkit_speedups import devkit_speedups

    for seed in range(3):
        accumulators = event_tables(seed)
        expected = MOTAccumulatorCustom.merge_event_dataframes(accumulators)
        with devkit_speedups():
            merged = MOTAccumulatorCustom.merge_event_dataframes(accumulators)
        assert merged.equals(expected) and merged.index.equals(expected.index)
        assert list(merged.dtypes) == list(expected.dtypes)


def test_devkit_speedups_compute_the_same_per_object_metrics():
    from motmetrics.metrics import events_to_df_map
    from nuscenes.eval.tracking import metrics as devkit_metrics
    from nuscenes.eval.tracking.mot import MOTAccumulatorCustom

    from nebp_lightning.eval import devkit_speedups as speedups

    for seed in range(4):
        df = events_to_df_map(MOTAccumulatorCustom.merge_event_dataframes(event_tables(seed)))
        frequencies = df.noraw.OId.value_counts()
        for name in ("num_fragmentations_custom", "track_initialization_duration", "longest_gap_duration"):
            want, got = getattr(devkit_metrics, name)(df, frequencies), getattr(speedups, name)(df, frequencies)
            assert (math.isnan(want) and math.isnan(got)) or got == want, name


def test_center_distances_are_scikit_learns_bit_for_bit():
    from sklearn.metrics.pairwise import euclidean_distances

    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (1, 7), (9, 1), (5, 40), (33, 12)]:
        gt = rng.uniform(-2000.0, 2000.0, 2) + rng.normal(0.0, 30.0, (n, 2))
        pred = gt[rng.integers(0, n, m)] + rng.normal(0.0, 1.0, (m, 2))
        assert np.array_equal(center_distances(gt, pred), euclidean_distances(gt, pred))


def test_bad_inputs_name_the_file_and_field(source, data_root, tmp_path):
    from nebp_lightning.eval import DevkitEvaluationError

    tokens = source.sample_tokens()
    result = write([], tokens[:-1], tmp_path / "short.json")
    with pytest.raises(DevkitEvaluationError, match=f"short.json.*{tokens[-1]}"):
        evaluate_fast(result, data_root, VERSION, VAL_SPLIT, tmp_path / "out")
    with pytest.raises(DevkitEvaluationError, match="nope"):
        evaluate_fast(write([], tokens, tmp_path / "ok.json"), data_root, VERSION, "nope", tmp_path / "out")
    content = json.loads(write(greedy_boxes(source)[:3], tokens, tmp_path / "bad.json").read_text())
    first = next(token for token, boxes in content["results"].items() if boxes)
    content["results"][first][0]["tracking_name"] = "tram"
    (tmp_path / "bad.json").write_text(json.dumps(content))
    with pytest.raises(ValueError, match=r"bad.json.*tracking_name"):
        evaluate_fast(tmp_path / "bad.json", data_root, VERSION, VAL_SPLIT, tmp_path / "out")
