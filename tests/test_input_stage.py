"""The input stage (score threshold, NMS within and across classes, cap) and the raw detector files."""

import json

import numpy as np
import pytest
import torch
import yaml

from nebp_lightning.cli import run_eval
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections, Frame, GroundTruthBox
from nebp_lightning.data.input_stage import ClassInputStage, InputStage, _best_threshold, estimate_input_stage
from nebp_lightning.data.synthetic import VAL_SPLIT, detections_path
from test_eval_cli import compose_eval
from test_nuscenes_loader import synthetic_root  # noqa: F401 (shared generated data root)



def _dets(xy, score):
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    z = torch.tensor(np.column_stack([xy, np.zeros((len(xy), 2))]))
    dets = ClassDetections.from_z(z)
    dets.score = torch.tensor(score, dtype=torch.float64)
    return dets


def _sample(rng, counts):
    out = {name: ClassDetections.empty() for name in TRACKING_CLASSES}
    for name, n in counts.items():
        out[name] = _dets(rng.uniform(-6, 6, (n, 2)), rng.permutation(np.linspace(0.01, 0.99, n)))
    return out


def _brute_force(detections, stage):
    """The stage by its definition, box by box in plain Python (scores distinct)."""
    def close(a, b, r):
        return r > 0 and (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 < r * r

    boxes = {name: [(float(s), tuple(xy)) for xy, s in zip(d.z[:, :2].tolist(), d.score.tolist())]
             for name, d in detections.items()}
    survivors = {}
    for name, items in boxes.items():
        s = stage.classes[name]
        kept = []
        for score, xy in sorted(items, reverse=True):
            if score >= s.score_threshold and not any(close(xy, k[1], s.nms_radius) for k in kept):
                kept.append((score, xy))
        survivors[name] = kept
    out = {}
    for name, kept in survivors.items():
        r = stage.classes[name].cross_nms_radius
        others = [b for o, k in survivors.items() if o != name for b in k]
        left = [b for b in kept if not any(close(b[1], o[1], r) and o[0] > b[0] for o in others)]
        out[name] = sorted(left, reverse=True)[: stage.classes[name].max_boxes]
    return out


@pytest.mark.parametrize("seed", range(6))
def test_stage_equals_a_brute_force_reference(seed):
    rng = np.random.default_rng(seed)
    detections = _sample(rng, {"car": 40, "truck": 15, "pedestrian": 25})
    stage = InputStage.from_mapping({
        "car": {"score_threshold": 0.2, "nms_radius": 1.5, "cross_nms_radius": 1.0, "max_boxes": 12},
        "truck": {"nms_radius": 2.5, "cross_nms_radius": 0.7},
        "pedestrian": {"score_threshold": 0.05, "nms_radius": 0.6, "max_boxes": 30},
    })
    got = stage.apply(detections)
    expected = _brute_force(detections, stage)
    for name in TRACKING_CLASSES:
        pairs = sorted(zip(got[name].score.tolist(), map(tuple, got[name].z[:, :2].tolist())), reverse=True)
        assert pairs == expected[name], name
    assert len(got["car"]) <= 12


def test_greedy_nms_properties():
    """Kept boxes are pairwise farther than r; every dropped box has a higher-scored kept box within r."""
    rng = np.random.default_rng(3)
    dets = _dets(rng.uniform(-3, 3, (60, 2)), rng.permutation(np.linspace(0.1, 0.9, 60)))
    stage = InputStage.from_mapping({"car": {"nms_radius": 1.0}})
    kept = stage.apply({**{n: ClassDetections.empty() for n in TRACKING_CLASSES}, "car": dets})["car"]
    kx, ks = kept.z[:, :2], kept.score
    d = torch.cdist(kx, kx) + torch.eye(len(kx)) * 10
    assert bool((d >= 1.0).all())
    kept_set = {tuple(x) for x in kx.tolist()}
    for xy, s in zip(dets.z[:, :2].tolist(), dets.score.tolist()):
        if tuple(xy) not in kept_set:
            near = torch.linalg.norm(kx - torch.tensor(xy), dim=1) < 1.0
            assert bool((near & (ks > s)).any())


def test_off_passes_everything_and_labels_are_dropped():
    rng = np.random.default_rng(0)
    detections = _sample(rng, {"car": 8})
    detections["car"].is_true = torch.ones(8, dtype=torch.bool)
    out = InputStage.off().apply(detections)
    assert torch.equal(out["car"].z, detections["car"].z)  # every box, in the file's order
    assert out["car"].is_true is None


def test_settings_precedence_and_errors():
    stage = InputStage.from_mapping({"car": {"score_threshold": 0.3, "nms_radius": 2.0}},
                                    overrides={"score_threshold": 0.1, "nms_radius": None},
                                    per_class={"car": {"max_boxes": 7}})
    assert stage.classes["car"] == ClassInputStage(score_threshold=0.1, nms_radius=2.0, max_boxes=7)
    assert stage.classes["bus"] == ClassInputStage(score_threshold=0.1)
    with pytest.raises(ValueError, match=r"input_stage.classes: unknown class\(es\) \['tank'\]"):
        InputStage.from_mapping({}, per_class={"tank": {}})
    with pytest.raises(ValueError, match=r"input_stage of class 'car': unknown setting\(s\) \['radius'\]"):
        InputStage.from_mapping({"car": {"radius": 1.0}})
    with pytest.raises(ValueError, match=r"score_threshold must lie in \[0, 1\]"):
        ClassInputStage(score_threshold=1.5)
    with pytest.raises(ValueError, match="max_boxes must be a positive integer"):
        ClassInputStage(max_boxes=0)


def test_threshold_estimate_equals_exhaustive_search():
    rng = np.random.default_rng(1)
    scores = np.round(np.concatenate([rng.beta(4, 2, 300), rng.beta(1, 8, 900)]), 3)
    is_true = np.arange(1200) < 300
    for cost in (1.0, 5.0, 50.0):
        t = _best_threshold(scores, is_true, cost)
        gain = lambda th: ((scores < th) & ~is_true).sum() - cost * ((scores < th) & is_true).sum()  # noqa: E731
        candidates = np.unique(np.append(scores, [0.0, 1.01]))
        best = max(gain(c) for c in candidates)
        assert gain(t) == best
        assert best == 0 or (scores < t).any()


def _frame(k, rng):
    """One frame: 6 cars with a true box each, a low-score shifted copy and a low-score truck hypothesis at
    the same place, plus background boxes."""
    gt = [GroundTruthBox(i, "car", (10.0 * i, 5.0), (0.0, 0.0), (1.9, 4.5, 1.6), 0.0) for i in range(6)]
    true_xy = np.array([b.xy for b in gt]) + rng.normal(0, 0.1, (6, 2))
    copies = true_xy + rng.normal(0, 0.8, (6, 2))
    background = rng.uniform(-50, 50, (20, 2))
    car = _dets(np.concatenate([true_xy, copies, background[:10]]),
                np.concatenate([rng.uniform(0.5, 0.95, 6), rng.uniform(0.05, 0.3, 6), rng.uniform(0.01, 0.12, 10)]))
    truck = _dets(np.concatenate([true_xy, background[10:]]),
                  np.concatenate([rng.uniform(0.05, 0.3, 6), rng.uniform(0.01, 0.12, 10)]))
    detections = {name: ClassDetections.empty() for name in TRACKING_CLASSES}
    detections.update(car=car, truck=truck)
    return Frame("scene", f"s{k}", 0.5 * k, (0.0, 0.0), detections, gt)


def test_estimation_removes_the_tail_and_keeps_the_objects():
    rng = np.random.default_rng(0)
    frames = [_frame(k, rng) for k in range(60)]
    stage = estimate_input_stage(frames, true_detection_cost=50.0)
    car, truck = stage.classes["car"], stage.classes["truck"]
    assert 0.12 <= car.score_threshold <= 0.5  # the background is cut, the true boxes (>= 0.5) are not
    assert car.nms_radius >= 0.75  # shifted copies go
    assert truck.score_threshold > 0.12 or truck.cross_nms_radius > 0.0  # other-class hypotheses go
    kept = [stage.apply(f.detections) for f in frames]
    assert all(len(k["car"]) == 6 for k in kept)
    assert sum(len(k["truck"]) for k in kept) <= 6


def test_raw_file_is_a_superset_padded_to_500(synthetic_root):
    clean = json.loads(detections_path(synthetic_root, VAL_SPLIT).read_text())["results"]
    raw_path = detections_path(synthetic_root, VAL_SPLIT, raw=True)
    assert raw_path.name == "val_raw.json"
    raw = json.loads(raw_path.read_text())["results"]
    assert set(raw) == set(clean)
    scores = []
    for token, boxes in clean.items():
        assert len(raw[token]) == 500
        key = lambda b: (tuple(b["translation"]), b["detection_name"], b["detection_score"])  # noqa: E731
        assert {key(b) for b in boxes} <= {key(b) for b in raw[token]}
        scores += [b["detection_score"] for b in raw[token] if key(b) not in {key(c) for c in boxes}]
    assert np.mean(np.asarray(scores) < 0.15) > 0.7  # the tail's scores are mostly below 0.15
    assert detections_path(synthetic_root, VAL_SPLIT, raw=True).stat().st_mtime == raw_path.stat().st_mtime


def test_eval_on_raw_detections_estimates_the_stage_and_tracks_well(data_cache, tmp_path, capsys):
    """eval.py's task in this process (test_eval_cli runs eval.py itself): the fast evaluator is the devkit's
    metrics (test_fast_eval), the test scenes are not read."""
    small = ["experiment=bp", "data.synthetic.num_train_scenes=3", "data.synthetic.num_val_scenes=1",
             "data.synthetic.num_test_scenes=1", "data.synthetic.scene_seconds=10", "progress=false", "eval.fast=true"]
    amota = {}
    for raw in ("false", "true"):
        out = tmp_path / f"raw-{raw}"
        amota[raw] = run_eval(compose_eval([*small, f"data.raw_detections={raw}"], out), out)["amota"]
        saved = yaml.safe_load((out / "class_params.yaml").read_text())
        assert set(saved["input_stage"]) == set(TRACKING_CLASSES)
        assert "estimating the input stage" in capsys.readouterr().err
    assert amota["false"] > 0.6
    assert amota["true"] > amota["false"] - 0.05, amota
