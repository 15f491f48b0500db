"""Per-class parameter estimation recovers the parameters of the data it is given."""

import logging

import numpy as np
import pytest
import torch

from nebp_lightning.bp.params import ClassParams, load_class_params
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.estimate import estimate_from_frames, save_class_params
from nebp_lightning.data.frames import ClassDetections, Frame, GroundTruthBox
from nebp_lightning.data.nuscenes import label_detections
from test_nuscenes_loader import SMALL, synthetic_root  # noqa: F401 (shared generated data root)

TRUTH = dict(detection_prob=0.8, clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, birth_mean=0.6,
             survival_prob=0.95, birth_vel_std=3.0, driving_noise_std=0.8)
DT = 0.5
HALF = 54.0
SCORE_TRUE, SCORE_FALSE = (4.0, 2.0), (2.0, 4.0)  # Beta parameters of true and false detection scores


def _simulate(seed=0, num_scenes=12, num_frames=40, outlier_prob=0.0, outlier_scale=1.0):
    """An independent model-exact simulator: white-jerk CA motion, Poisson births, geometric deaths,
    Bernoulli detections with Gaussian noise, Poisson clutter uniform on the ROI (ego fixed at 0). With
    outlier_prob a detection's position noise has outlier_scale times the std (a displaced box)."""
    rng = np.random.default_rng(seed)
    t = TRUTH
    gain = np.array([DT**3 / 6, DT**2 / 2, DT])
    transition = np.array([[1, DT, DT**2 / 2], [0, 1, DT], [0, 0, 1]])
    scenes, instance = [], 0
    for s in range(num_scenes):
        objects = {}  # instance -> state [3, 2] (position, velocity, acceleration per axis)
        frames = []
        for k in range(num_frames):
            for i in list(objects):
                if rng.random() > t["survival_prob"]:
                    del objects[i]
                else:
                    objects[i] = transition @ objects[i] + np.outer(gain, rng.normal(0, t["driving_noise_std"], 2))
            for _ in range(rng.poisson(6.0 if k == 0 else t["birth_mean"])):
                state = np.zeros((3, 2))
                state[0] = rng.uniform(-45, 45, 2)
                state[1] = rng.normal(0, t["birth_vel_std"], 2)
                objects[instance] = state
                instance += 1
            gt, z, score = [], [], []
            for i, x in objects.items():
                # velocity as the devkit would see it is the annotation's own; use the true velocity
                gt.append(GroundTruthBox(i, "car", tuple(x[0]), tuple(x[1]), (1.9, 4.5, 1.6), 0.0))
                if rng.random() < t["detection_prob"]:
                    std = t["meas_std_pos"] * (outlier_scale if outlier_prob and rng.random() < outlier_prob else 1.0)
                    z.append(np.concatenate([x[0] + rng.normal(0, std, 2),
                                             x[1] + rng.normal(0, t["meas_std_vel"], 2)]))
                    score.append(rng.beta(*SCORE_TRUE))
            for _ in range(rng.poisson(t["clutter_mean"])):
                z.append(np.concatenate([rng.uniform(-HALF, HALF, 2), rng.normal(0, 2, 2)]))
                score.append(rng.beta(*SCORE_FALSE))
            z = torch.tensor(np.array(z).reshape(-1, 4))
            detections = {name: ClassDetections.empty() for name in TRACKING_CLASSES}
            detections["car"] = ClassDetections.from_z(z)
            detections["car"].score = torch.tensor(score, dtype=torch.float64)
            detections = {name: label_detections(d, gt, name) for name, d in detections.items()}
            frames.append(Frame(f"scene{s}", f"s{s}-{k}", k * DT, (0.0, 0.0), detections, gt))
        scenes.append(frames)
    return scenes


@pytest.fixture(scope="module")
def simulated():
    return _simulate()


# Stated tolerances (relative): the estimators are consistent for this model; the remaining bias comes from
# the gate (clutter inside an undetected object's gate counts as a detection, residuals are cut at 2 m)
# and objects leaving the ROI.
TOLERANCE = dict(detection_prob=0.03, clutter_mean=0.1, meas_std_pos=0.08, meas_std_vel=0.08, birth_mean=0.2,
                 survival_prob=0.01, birth_vel_std=0.1, driving_noise_std=0.15)


def test_recovers_simulated_parameters(simulated):
    params = estimate_from_frames(simulated, roi_half_width=HALF)
    car = params["car"]
    assert set(car) == set(TRUTH)
    for key, truth in TRUTH.items():
        assert car[key] == pytest.approx(truth, rel=TOLERANCE[key]), key
    ClassParams(**car)  # every estimate is a valid parameter value


def test_outlier_fit_recovers_the_scale_mixture():
    """fit_outlier_mixture against samples of its own model: inlier and outlier Gaussians and clutter uniform on
    the disk, truncated to it (tolerances: a few standard errors of 20,000 samples)."""
    from nebp_lightning.data.estimate import OUTLIER_RADIUS, fit_outlier_mixture

    rng = np.random.default_rng(1)
    std = np.where(rng.random(20000) < 0.1, 0.3 * 4.0, 0.3)
    r = rng.normal(0.0, 1.0, (20000, 2)) * std[:, None]
    r = r[np.hypot(*r.T) <= OUTLIER_RADIUS]
    angle, radius = rng.uniform(0, 2 * np.pi, 600), OUTLIER_RADIUS * np.sqrt(rng.random(600))
    r = np.concatenate([r, np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)])
    fit = fit_outlier_mixture(r)
    assert fit["meas_std_pos"] == pytest.approx(0.3, rel=0.02)
    assert fit["outlier_scale"] == pytest.approx(4.0, rel=0.06)
    assert fit["outlier_prob"] == pytest.approx(0.1, rel=0.1)
    # a box 4.5 m off is clutter more likely than its object's; one 1 m off is its object's
    far = np.flatnonzero(np.hypot(*r.T) > 4.5)
    near = np.flatnonzero(np.hypot(*r.T) < 1.0)
    assert fit["responsibility"](far).mean() < 0.5 < fit["responsibility"](near).min()


def test_outlier_estimate_counts_displaced_boxes_as_detections():
    """With displaced boxes (15 % of detections with 5 times the position std, 41 % of those past the 2 m
    labelling gate) the plain estimate counts them as misses and clutter; tracker.estimate_outliers recovers
    p_d, mu_FA, s_p and the mixture."""
    scenes = _simulate(seed=3, outlier_prob=0.15, outlier_scale=5.0)
    plain = estimate_from_frames(scenes, roi_half_width=HALF)["car"]
    car = estimate_from_frames(scenes, roi_half_width=HALF, outliers=True)["car"]
    assert plain["detection_prob"] < TRUTH["detection_prob"] - 0.02
    assert plain["clutter_mean"] > TRUTH["clutter_mean"] * 1.2
    assert plain["meas_std_pos"] > TRUTH["meas_std_pos"] * 1.2
    assert car["detection_prob"] == pytest.approx(TRUTH["detection_prob"], abs=0.02)
    assert car["clutter_mean"] == pytest.approx(TRUTH["clutter_mean"], rel=0.15)
    assert car["meas_std_pos"] == pytest.approx(TRUTH["meas_std_pos"], rel=0.05)
    assert car["outlier_prob"] == pytest.approx(0.15, rel=0.2)
    assert car["outlier_scale"] == pytest.approx(5.0, rel=0.1)
    ClassParams(**car)
    for name in ("bicycle", "pedestrian"):  # no annotations: nothing to fit
        assert "outlier_prob" not in estimate_from_frames(scenes[:2], roi_half_width=HALF, outliers=True)[name]


def test_classes_without_samples_keep_defaults_with_a_warning(simulated, caplog):
    with caplog.at_level(logging.WARNING, logger="nebp_lightning.data.estimate"):
        params = estimate_from_frames(simulated[:2], roi_half_width=HALF)
    # no pedestrian annotation and no pedestrian detection: only the per-frame rates can be estimated
    assert set(params["pedestrian"]) == {"clutter_mean", "birth_mean"}
    assert "class pedestrian: fewer than 20 samples" in caplog.text
    assert "detection_prob (0 samples)" in caplog.text


def test_save_round_trip(tmp_path, simulated):
    params = estimate_from_frames(simulated[:3], roi_half_width=HALF)
    for suffix in (".yaml", ".json"):
        path = save_class_params(params, tmp_path / f"sub/params{suffix}")
        loaded = load_class_params(path)
        assert loaded == params
        assert all(isinstance(v, float) for values in loaded.values() for v in values.values())


def test_a_parameter_file_reads_without_the_removed_parameters(tmp_path):
    """score_log_ratio (the detection score in BP, docs/results.md "Tried and not kept") in a file written before
    its removal is left out, so the file still gives valid ClassParams."""
    path = tmp_path / "class_params.yaml"
    path.write_text("car:\n  clutter_mean: 2.0\n  score_log_ratio: [0.5, -0.5]\ninput_stage:\n  car: {}\n")
    loaded = load_class_params(path)
    assert loaded == {"car": {"clutter_mean": 2.0}, "input_stage": {"car": {}}}
    ClassParams(**loaded["car"])


def test_unlabelled_frames_are_rejected():
    dets = {name: ClassDetections.empty() for name in TRACKING_CLASSES}
    frame = Frame("sc", "tok1", 0.0, (0.0, 0.0), dets, [])
    with pytest.raises(ValueError, match="frame tok1: detections of bicycle carry no labels"):
        estimate_from_frames([[frame]])


def test_recovers_the_synthetic_detector_model(synthetic_root):
    """On the synthetic data set, the estimates of the car class agree with what the simulator's detector
    model (nebp_lightning.data.synthetic.detector) implies for the annotations of the training split.

    Tolerances: detection probability 0.04 absolute (binomial std ~0.011 here), noise stds 10 %, clutter
    10 % of the implied rate (the class's clutter knob plus the duplicates, which are unmatched detections).
    Small classes are not compared: a pedestrian's 0.6 m gate cuts off far detections (noise grows with
    distance), which lowers its estimated p_d and std and raises its clutter, as it does on real data.
    """
    from nebp_lightning.data.estimate import estimate_class_params
    from nebp_lightning.data.nuscenes import NuScenesSource
    from nebp_lightning.data.synthetic import TRAIN_SPLIT, detections_path
    from nebp_lightning.data.synthetic.detector import correct_class_detection_prob, pos_noise_std, vel_noise_std

    source = NuScenesSource(synthetic_root, SMALL.version, TRAIN_SPLIT, detections_path(synthetic_root, TRAIN_SPLIT))
    car = estimate_class_params(source)["car"]
    p_d, s_p, s_v = [], [], []
    for scene in source.scene_tokens:
        for frame in source.frames(scene):
            for box in frame.ground_truth:
                offset = np.asarray(box.xy) - np.asarray(frame.ego_xy)
                if box.tracking_name == "car" and np.all(np.abs(offset) <= source.roi_half_width):
                    d = float(np.linalg.norm(offset))
                    # the devkit's ground truth only holds boxes with points; occluded ones have radar points only
                    ann = _annotation(source, frame.sample_token, box)
                    p_d.append(float(correct_class_detection_prob(SMALL, "car", d, ann["num_lidar_pts"] == 0)))
                    s_p.append(float(pos_noise_std(SMALL, d)))
                    s_v.append(float(vel_noise_std(SMALL, d)))
    p_d, s_p, s_v = map(np.asarray, (p_d, s_p, s_v))
    assert len(p_d) > 500
    num_frames = len(source.sample_tokens())
    assert car["detection_prob"] == pytest.approx(p_d.mean(), abs=0.04)
    # matched detections are weighted by their detection probability
    assert car["meas_std_pos"] == pytest.approx(np.sqrt((p_d * s_p**2).sum() / p_d.sum()), rel=0.1)
    assert car["meas_std_vel"] == pytest.approx(np.sqrt((p_d * s_v**2).sum() / p_d.sum()), rel=0.1)
    implied_clutter = SMALL.clutter_mean["car"] + SMALL.duplicate_prob * p_d.sum() / num_frames
    assert car["clutter_mean"] == pytest.approx(implied_clutter, rel=0.1)


def _annotation(source, sample_token, box):
    nusc = source.nusc
    for token in nusc.get("sample", sample_token)["anns"]:
        ann = nusc.get("sample_annotation", token)
        if ann["translation"][:2] == list(box.xy):
            return ann
    raise AssertionError(f"no annotation at {box.xy} in sample {sample_token}")
