"""The synthetic nuScenes world: a devkit-loadable data root, deterministic, cached, with a known detector."""

import hashlib
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from nuscenes import NuScenes
from scipy.optimize import linear_sum_assignment

import nebp_lightning.data.synthetic as synthetic
from nebp_lightning.data.classes import NON_TRACKING_DETECTION_CLASSES, TRACKING_CLASSES, tracking_class_of_category
from nebp_lightning.data.synthetic import (TEST_SPLIT, TRAIN_SPLIT, VAL_SPLIT, SyntheticConfig, default_data_root,
                                           detections_path, ensure_dataset, generate)
from nebp_lightning.data.synthetic.detector import correct_class_detection_prob, pos_noise_std, vel_noise_std
from nebp_lightning.errors import ConfigError

# The base detector model (no outliers, no phantoms) is what the statistical checks below compare with;
# outliers and phantoms have tests of their own.
SMALL = SyntheticConfig(seed=7, num_train_scenes=3, num_val_scenes=1, num_test_scenes=1, scene_seconds=10.0,
                        outlier_prob=0.0, phantoms_per_scene=0.0)
TINY = SyntheticConfig(seed=1, num_train_scenes=1, num_val_scenes=1, num_test_scenes=1, scene_seconds=3.0)


@pytest.fixture(scope="session")
def root(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synthetic") / "root", SMALL)


@pytest.fixture(scope="session")
def nusc(root):
    from nuscenes import NuScenes

    return NuScenes(SMALL.version, str(root), verbose=False)


def yaw_of(q) -> float:
    return 2.0 * np.arctan2(q[3], q[0])


@pytest.fixture(scope="session")
def matches(root, nusc):
    """Hungarian matching of each split's detections to annotations of the same class (xy distance, 2 m gate).

    Returns rows (class, distance, occluded, detected, det, ann, ego) per annotation in the ROI and the
    unmatched detections.
    """
    rows, unmatched = [], []
    for split in (TRAIN_SPLIT, VAL_SPLIT):
        results = json.loads(detections_path(root, split).read_text())["results"]
        for token, boxes in results.items():
            sample = nusc.get("sample", token)
            ego = np.array(nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
                                    ["ego_pose_token"])["translation"][:2])
            anns = [nusc.get("sample_annotation", a) for a in sample["anns"]]
            for cls in TRACKING_CLASSES:
                gt = [a for a in anns if tracking_class_of_category(a["category_name"]) == cls
                      and np.all(np.abs(np.array(a["translation"][:2]) - ego) <= SMALL.roi_half_width)]
                det = [b for b in boxes if b["detection_name"] == cls]
                matched = {}
                if gt and det:
                    cost = np.linalg.norm(np.array([a["translation"][:2] for a in gt])[:, None]
                                          - np.array([b["translation"][:2] for b in det])[None], axis=-1)
                    for i, j in zip(*linear_sum_assignment(cost)):
                        if cost[i, j] <= 2.0:
                            matched[i] = j
                for i, a in enumerate(gt):
                    d = float(np.linalg.norm(np.array(a["translation"][:2]) - ego))
                    rows.append((cls, d, a["num_lidar_pts"] == 0, i in matched,
                                 det[matched[i]] if i in matched else None, a, ego))
                unmatched += [b for j, b in enumerate(det) if j not in matched.values()]
    return rows, unmatched


def test_root_loads_with_devkit_and_splits_name_existing_scenes(root, nusc):
    assert len(nusc.scene) == 5
    splits = json.loads((root / SMALL.version / "splits.json").read_text())
    assert set(splits) == {TRAIN_SPLIT, VAL_SPLIT, TEST_SPLIT}
    names = {s["name"] for s in nusc.scene}
    assert set(splits[TRAIN_SPLIT]) | set(splits[VAL_SPLIT]) | set(splits[TEST_SPLIT]) == names
    assert len(splits[TRAIN_SPLIT]) == 3 and len(splits[VAL_SPLIT]) == 1 and len(splits[TEST_SPLIT]) == 1
    from nuscenes.utils.splits import create_splits_scenes

    official = {n for scenes in create_splits_scenes().values() for n in scenes}
    assert not names & official
    assert not {TRAIN_SPLIT, VAL_SPLIT, TEST_SPLIT} & set(create_splits_scenes())
    for scene in nusc.scene:
        tokens, token = [], scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            assert "LIDAR_TOP" in sample["data"]
            tokens.append(token)
            token = sample["next"]
        assert tokens[-1] == scene["last_sample_token"] and len(tokens) == SMALL.num_frames
        stamps = [nusc.get("sample", t)["timestamp"] for t in tokens]
        assert np.allclose(np.diff(stamps), 1e6 / SMALL.keyframe_hz)
    assert (root / nusc.map[0]["filename"]).stat().st_size == 0


def test_annotations_are_realistic(nusc):
    anns = nusc.sample_annotation
    q = np.array([a["rotation"] for a in anns])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5) and np.allclose(q[:, 1:3], 0.0)
    lidar = np.array([a["num_lidar_pts"] for a in anns])
    radar = np.array([a["num_radar_pts"] for a in anns])
    assert ((lidar == 0) & (radar == 0)).any() and (lidar > 0).mean() > 0.85
    assert {len(a["attribute_tokens"]) for a in anns} == {0, 1}
    distance = []
    for a in anns:
        sd = nusc.get("sample_data", nusc.get("sample", a["sample_token"])["data"]["LIDAR_TOP"])
        distance.append(np.linalg.norm(np.array(a["translation"][:2])
                                       - nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2]))
    distance = np.array(distance)
    visible = lidar > 0
    assert np.median(lidar[visible & (distance < 20)]) > 3 * np.median(lidar[visible & (distance > 40)])
    by_class = defaultdict(list)
    for a in anns:
        by_class[tracking_class_of_category(a["category_name"])].append(a["size"])
    assert np.allclose(np.median(by_class["car"], axis=0), [1.95, 4.6, 1.7], rtol=0.15)
    assert np.allclose(np.median(by_class["pedestrian"], axis=0), [0.7, 0.7, 1.8], rtol=0.15)
    per_scene = defaultdict(set)
    for inst in nusc.instance:
        per_scene[nusc.get("sample", nusc.get("sample_annotation", inst["first_annotation_token"])
                           ["sample_token"])["scene_token"]].add(inst["token"])
    assert all(15 <= len(v) <= 60 for v in per_scene.values())


def test_devkit_velocities_agree_with_detection_velocities(nusc, matches):
    """Annotations carry no velocity; the devkit's prev/next difference must match the simulated motion
    that the detector reports with noise s_v(d)."""
    rows, _ = matches
    z, speeds = [], []
    for cls, d, occluded, detected, det, ann, ego in rows:
        if detected and ann["prev"] and ann["next"]:
            v = nusc.box_velocity(ann["token"])[:2]
            z.append((np.array(det["velocity"]) - v) / vel_noise_std(SMALL, d))
            speeds.append(np.linalg.norm(v))
    z = np.concatenate(z)
    robust_std = 1.4826 * np.median(np.abs(z - np.median(z)))
    assert 0.8 < robust_std < 1.25
    assert np.mean(np.array(speeds) > 1.0) > 0.3 and np.mean(np.array(speeds) < 0.1) > 0.1  # moving and parked


def test_detection_files_have_every_sample_and_valid_boxes(root, nusc):
    splits = json.loads((root / SMALL.version / "splits.json").read_text())
    seen = set()
    for split in (TRAIN_SPLIT, VAL_SPLIT, TEST_SPLIT):
        submission = json.loads(detections_path(root, split).read_text())
        assert submission["meta"]["use_lidar"] is True and submission["meta"]["use_camera"] is False
        scenes = {s["token"] for s in nusc.scene if s["name"] in splits[split]}
        expected = {s["token"] for s in nusc.sample if s["scene_token"] in scenes}
        assert set(submission["results"]) == expected
        seen |= expected
        names = set()
        for token, boxes in submission["results"].items():
            assert len(boxes) <= 500
            for b in boxes:
                assert b["sample_token"] == token
                assert len(b["translation"]) == 3 and len(b["size"]) == 3 and min(b["size"]) > 0
                assert len(b["velocity"]) == 2 and np.isfinite(b["velocity"]).all()
                assert abs(np.linalg.norm(b["rotation"]) - 1.0) < 1e-5
                assert 0.0 < b["detection_score"] <= 1.0
                assert isinstance(b["attribute_name"], str)
                names.add(b["detection_name"])
        assert names <= set(TRACKING_CLASSES) | set(NON_TRACKING_DETECTION_CLASSES)
        assert {"car", "pedestrian", "barrier", "traffic_cone"} <= names
    assert seen == {s["token"] for s in nusc.sample}
    assert detections_path(root, TRAIN_SPLIT).name == "train.json"
    with pytest.raises(ConfigError, match="split 'test'"):
        detections_path(root, "test")


def test_detection_probability_matches_the_config(matches):
    rows, _ = matches
    visible = [r for r in rows if not r[2]]
    detected = np.array([r[3] for r in visible], dtype=float)
    expected = np.array([correct_class_detection_prob(SMALL, r[0], r[1], False) for r in visible])
    tolerance = 4 * np.sqrt((expected * (1 - expected)).sum()) / len(visible) + 0.01
    assert abs(detected.mean() - expected.mean()) < tolerance
    for cls in ("car", "pedestrian"):
        mask = np.array([r[0] == cls for r in visible])
        e = expected[mask]
        assert abs(detected[mask].mean() - e.mean()) < 4 * np.sqrt((e * (1 - e)).sum()) / mask.sum() + 0.01
    # Distance dependence: the miss rate grows with distance as the config says.
    d = np.array([r[1] for r in visible])
    near, far = d < 20, d > 40
    assert detected[near].mean() - detected[far].mean() > 0.5 * (expected[near].mean() - expected[far].mean())
    occluded = np.array([r[3] for r in rows if r[2]], dtype=float)
    assert occluded.mean() < 0.35  # occluded_detection_prob 0.1, a few chance matches


def test_position_noise_matches_the_config_and_grows_with_distance(matches):
    rows, _ = matches
    pairs = [(r[1], np.array(r[4]["translation"][:2]) - r[5]["translation"][:2]) for r in rows if r[3]]
    d = np.array([p[0] for p in pairs])
    err = np.stack([p[1] for p in pairs])
    for mask in (d < 25, d > 35):
        z = err[mask] / pos_noise_std(SMALL, d[mask])[:, None]
        robust_std = 1.4826 * np.median(np.abs(z))
        assert 0.85 < robust_std < 1.15, (mask.sum(), robust_std)
    raw_near = 1.4826 * np.median(np.abs(err[d < 15]))
    raw_far = 1.4826 * np.median(np.abs(err[d > 40]))
    assert raw_far > 1.5 * raw_near


def test_scores_separate_true_and_false_detections_only_partly(matches):
    rows, unmatched = matches
    true_scores = np.array([r[4]["detection_score"] for r in rows if r[3]])
    false_scores = np.array([b["detection_score"] for b in unmatched])
    assert true_scores.mean() - false_scores.mean() > 0.2
    assert (false_scores > 0.6).mean() > 0.05 and (true_scores < 0.4).mean() > 0.05
    frames = len({r[5]["sample_token"] for r in rows})
    expected_clutter = sum(SMALL.clutter_mean.values())
    assert 0.8 * expected_clutter < len(unmatched) / frames < 1.4 * expected_clutter


def test_same_seed_gives_identical_files_and_another_seed_different(tmp_path):
    def digest(root: Path) -> dict[str, str]:
        return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    first = digest(generate(tmp_path / "a", TINY))
    assert first == digest(generate(tmp_path / "b", TINY))
    other = digest(generate(tmp_path / "c", SyntheticConfig(**{**TINY.to_dict(), "seed": 2})))
    assert set(other) == set(first)
    for name in ("detections/val.json", "bev/world.npz", f"{TINY.version}/sample_annotation.json"):
        assert other[name] != first[name]


def test_test_scenes_come_after_train_and_val_and_leave_them_unchanged(tmp_path):
    """Scene i is simulated from the stream (seed, i): a held-out test split must not move the train and val
    scenes of a data set (annotations, detections, BEV world) by a single bit."""
    without = generate(tmp_path / "without", SyntheticConfig(**{**TINY.to_dict(), "num_test_scenes": 0}))
    with_test = generate(tmp_path / "with", SyntheticConfig(**{**TINY.to_dict(), "num_test_scenes": 2}))
    splits = json.loads((with_test / TINY.version / "splits.json").read_text())
    assert splits == {TRAIN_SPLIT: ["synth-0000"], VAL_SPLIT: ["synth-0001"], TEST_SPLIT: ["synth-0002", "synth-0003"]}
    assert json.loads((without / TINY.version / "splits.json").read_text())[TEST_SPLIT] == []
    for split in (TRAIN_SPLIT, VAL_SPLIT):
        assert detections_path(without, split).read_bytes() == detections_path(with_test, split).read_bytes()
    assert json.loads(detections_path(with_test, TEST_SPLIT).read_text())["results"]
    for table in ("scene", "sample", "sample_annotation", "instance", "ego_pose", "sample_data"):
        old = json.loads((without / TINY.version / f"{table}.json").read_text())
        new = json.loads((with_test / TINY.version / f"{table}.json").read_text())
        assert new[:len(old)] == old and len(new) > len(old), table
    old, new = np.load(without / "bev" / "world.npz"), np.load(with_test / "bev" / "world.npz")
    for key in old.files:
        if old[key].ndim:
            assert np.array_equal(new[key][:len(old[key])], old[key]), key
        else:
            assert new[key] == old[key], key


def test_with_split_streams_a_larger_train_or_val_split_leaves_the_test_split_unchanged(tmp_path):
    """data.synthetic.split_streams=true: each split from its own streams, so growing train and val keeps the
    test scenes (detections, annotations' boxes, BEV signatures) bit for bit; the default keeps today's data."""
    small = SyntheticConfig(**{**TINY.to_dict(), "split_streams": True, "num_test_scenes": 1})
    large = SyntheticConfig(**{**small.to_dict(), "num_train_scenes": 2, "num_val_scenes": 2})
    a, b = generate(tmp_path / "small", small), generate(tmp_path / "large", large)
    assert json.loads((b / TINY.version / "splits.json").read_text()) == {
        TRAIN_SPLIT: ["synth-0000", "synth-0001"], VAL_SPLIT: ["synth-1000", "synth-1001"], TEST_SPLIT: ["synth-2000"]}
    assert detections_path(a, TEST_SPLIT).read_bytes() == detections_path(b, TEST_SPLIT).read_bytes()
    assert detections_path(a, VAL_SPLIT).read_bytes() != detections_path(b, VAL_SPLIT).read_bytes()  # 2 scenes now

    def test_boxes(root):
        nusc_samples = {s["token"] for s in json.loads((root / TINY.version / "sample.json").read_text())
                        if s["scene_token"] in {sc["token"] for sc in json.loads(
                            (root / TINY.version / "scene.json").read_text()) if sc["name"] == "synth-2000"}}
        return sorted((a["sample_token"], tuple(a["translation"]), tuple(a["size"]))
                      for a in json.loads((root / TINY.version / "sample_annotation.json").read_text())
                      if a["sample_token"] in nusc_samples)

    assert test_boxes(a) == test_boxes(b) and test_boxes(a)
    sig_a, sig_b = np.load(a / "bev" / "world.npz"), np.load(b / "bev" / "world.npz")
    for key in ("signature_base", "signature_drift"):  # per instance; the test instances' block comes last
        assert len(sig_b[key]) > len(sig_a[key]) and np.array_equal(sig_a[key][-1], sig_b[key][-1]), key
    assert small.short_hash() != TINY.short_hash()
    assert SyntheticConfig(**{**TINY.to_dict(), "split_streams": False}).short_hash() == TINY.short_hash()
    with pytest.raises(ConfigError, match="split_streams must be true or false"):
        SyntheticConfig(**{**TINY.to_dict(), "split_streams": "yes"})


def test_ensure_dataset_generates_once_then_reuses(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("NEBP_DATA_CACHE", str(tmp_path / "cache"))
    root = default_data_root(TINY)
    assert root.parent == tmp_path / "cache" and root.name == TINY.short_hash()
    assert default_data_root(SyntheticConfig(**{**TINY.to_dict(), "seed": 2})) != root
    assert ensure_dataset(TINY) == root
    assert "Generating" in capsys.readouterr().out and (root / synthetic.CONFIG_FILE).is_file()

    def must_not_run(*args, **kwargs):
        raise AssertionError("ensure_dataset regenerated an existing data root")

    monkeypatch.setattr(synthetic, "generate", must_not_run)
    assert ensure_dataset(TINY) == root
    assert capsys.readouterr().out == ""
    assert [p.name for p in root.parent.iterdir()] == [root.name]  # no temporary directory left
    with pytest.raises(ValueError, match=r"synthetic_config.json.*\['seed'\]"):
        ensure_dataset(SyntheticConfig(**{**TINY.to_dict(), "seed": 5}), root=root)


def test_interrupted_generation_leaves_no_data_root(tmp_path, monkeypatch):
    def interrupted(root, config):
        (Path(root) / "half.json").write_text("{}")
        raise KeyboardInterrupt

    monkeypatch.setattr(synthetic, "generate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(TINY, root=tmp_path / "root")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "file").write_text("x")
    with pytest.raises(ConfigError, match="not a synthetic data root"):
        ensure_dataset(TINY, root=tmp_path / "other")


def test_bad_config_is_rejected_with_the_field_name():
    with pytest.raises(ValueError, match=r"class_mix: missing classes \['bus'\]"):
        SyntheticConfig(class_mix={c: 1.0 for c in TRACKING_CLASSES if c != "bus"})
    with pytest.raises(ValueError, match="detection_prob_near"):
        SyntheticConfig(detection_prob_near=1.5)
    with pytest.raises(ValueError, match=r"data.synthetic: unknown SyntheticConfig field\(s\) \['sed'\]"):
        SyntheticConfig.from_dict({"sed": 1}, where="data.synthetic")
    assert SyntheticConfig.from_dict(SMALL.to_dict()) == SMALL


def test_default_config_has_the_documented_size():
    c = SyntheticConfig()
    assert (c.num_train_scenes, c.num_val_scenes, c.num_test_scenes, c.num_frames) == (16, 4, 8, 40)
    assert c.class_mix["car"] == max(c.class_mix.values())


def test_tracking_eval_runs_on_the_val_split(root, nusc, tmp_path):
    """A ground-truth-derived submission with noisy per-track scores evaluates with the official devkit."""
    pytest.importorskip("motmetrics")
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    results = json.loads(detections_path(root, VAL_SPLIT).read_text())["results"]
    rng = np.random.default_rng(0)
    track_score: dict[str, float] = {}
    submission = {}
    for token in results:
        boxes = []
        for a in (nusc.get("sample_annotation", t) for t in nusc.get("sample", token)["anns"]):
            name = tracking_class_of_category(a["category_name"])
            score = track_score.setdefault(a["instance_token"], float(rng.uniform(0.3, 1.0)))
            boxes.append({"sample_token": token, "translation": a["translation"], "size": a["size"],
                          "rotation": a["rotation"], "velocity": [0.0, 0.0], "tracking_id": a["instance_token"],
                          "tracking_name": name, "tracking_score": score})
        submission[token] = boxes
    path = tmp_path / "tracking.json"
    path.write_text(json.dumps({"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                                         "use_map": False, "use_external": False}, "results": submission}))
    summary = TrackingEval(config=config_factory("tracking_nips_2019"), result_path=str(path), eval_set=VAL_SPLIT,
                           output_dir=str(tmp_path / "eval"), nusc_version=SMALL.version,
                           nusc_dataroot=str(root), verbose=False).main(render_curves=False)
    assert 0.9 < summary["amota"] <= 1.0


def _unmatched_per_frame(root, config):
    nusc = NuScenes(config.version, str(root), verbose=False)
    results = json.loads(detections_path(root, TRAIN_SPLIT).read_text())["results"]
    out = []
    for sample in sorted(nusc.sample, key=lambda s: (s["scene_token"], s["timestamp"])):
        anns = [nusc.get("sample_annotation", t) for t in sample["anns"]]
        gt = np.array([a["translation"][:2] for a in anns]).reshape(-1, 2)
        dets = [d for d in results[sample["token"]] if d["detection_name"] == "car"]
        xy = np.array([d["translation"][:2] for d in dets]).reshape(-1, 2)
        far = np.linalg.norm(xy[:, None] - gt[None], axis=2).min(1) > 3.0 if len(gt) else np.ones(len(xy), bool)
        out.append((sample["scene_token"], xy[far]))
    return out


def test_phantoms_are_persistent_false_detections(tmp_path):
    """Phantoms recur at the same place frame after frame; uniform clutter does not."""
    base = dict(seed=3, num_train_scenes=2, num_val_scenes=0, num_test_scenes=0,
                scene_seconds=10.0, outlier_prob=0.0,
                class_mix={c: (1.0 if c == "car" else 0.0) for c in SyntheticConfig().class_mix},
                clutter_mean={c: 0.0 for c in SyntheticConfig().clutter_mean}, duplicate_prob=0.0,
                class_confusion_prob=0.0)
    phantom_cfg = SyntheticConfig(**base, phantoms_per_scene=6.0, phantom_frames_min=15, phantom_frames_max=20)
    frames = _unmatched_per_frame(generate(tmp_path / "phantoms", phantom_cfg), phantom_cfg)
    recurring = total = 0
    for (scene_a, prev), (scene_b, cur) in zip(frames, frames[1:]):
        if scene_a != scene_b or not len(cur):
            continue
        total += len(cur)
        if len(prev):
            recurring += int((np.linalg.norm(cur[:, None] - prev[None], axis=2).min(1) < 2.0).sum())
    assert total > 20 and recurring / total > 0.5, (recurring, total)

    clutter_cfg = SyntheticConfig(**{**base, "clutter_mean": {c: (3.0 if c == "car" else 0.0) for c in base["clutter_mean"]}},
                                  phantoms_per_scene=0.0)
    frames = _unmatched_per_frame(generate(tmp_path / "clutter", clutter_cfg), clutter_cfg)
    recurring = total = 0
    for (scene_a, prev), (scene_b, cur) in zip(frames, frames[1:]):
        if scene_a == scene_b and len(cur) and len(prev):
            total += len(cur)
            recurring += int((np.linalg.norm(cur[:, None] - prev[None], axis=2).min(1) < 2.0).sum())
    assert total > 20 and recurring / total < 0.1, (recurring, total)


def test_outliers_give_the_position_error_a_heavy_tail(tmp_path):
    cfg = SyntheticConfig(seed=5, num_train_scenes=2, num_val_scenes=0, num_test_scenes=0,
                          scene_seconds=10.0, outlier_prob=0.3,
                          outlier_std=2.0, phantoms_per_scene=0.0, duplicate_prob=0.0,
                          clutter_mean={c: 0.0 for c in SyntheticConfig().clutter_mean})
    root = generate(tmp_path / "outliers", cfg)
    nusc = NuScenes(cfg.version, str(root), verbose=False)
    results = json.loads(detections_path(root, TRAIN_SPLIT).read_text())["results"]
    errors = []
    for sample in nusc.sample:
        gt = np.array([nusc.get("sample_annotation", t)["translation"][:2] for t in sample["anns"]]).reshape(-1, 2)
        for det in results[sample["token"]]:
            if len(gt) and det["detection_name"] in TRACKING_CLASSES:
                errors.append(np.linalg.norm(gt - np.array(det["translation"][:2]), axis=1).min())
    errors = np.array(errors)
    # Without outliers the error is below 1 m for nearly all detections (noise std <= 0.5 m in the ROI); with
    # them, 0.3 * P(Rayleigh(2 m) > 1 m) = 0.3 * 0.88 = 0.26 of the detections are farther.
    assert 0.18 < (errors > 1.0).mean() < 0.34
