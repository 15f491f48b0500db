"""The synthetic world's LIDAR_TOP sweeps (data.synthetic.write_sweeps): devkit-readable, where the boxes are."""

import hashlib
import json

import numpy as np
import pytest
from nuscenes import NuScenes
from nuscenes.utils.data_classes import Box, LidarPointCloud
from pyquaternion import Quaternion

from nebp_lightning.data.synthetic import SyntheticConfig, generate
from nebp_lightning.data.synthetic.lidar import MAX_OBJECT_POINTS, sweep
from nebp_lightning.errors import ConfigError

TINY = SyntheticConfig(seed=3, num_train_scenes=1, num_val_scenes=1, num_test_scenes=0, scene_seconds=3.0)
SWEEPS = SyntheticConfig(**{**TINY.to_dict(), "write_sweeps": True})


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweeps")
    return generate(base / "plain", TINY), generate(base / "sweeps", SWEEPS)


@pytest.fixture(scope="module")
def nusc(roots):
    return NuScenes(SWEEPS.version, str(roots[1]), verbose=False)


def files(root):
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_without_write_sweeps_the_data_root_and_its_hash_are_unchanged(roots):
    plain, with_sweeps = map(files, roots)
    sweeps = {name for name in with_sweeps if name.startswith("samples/LIDAR_TOP/")}
    assert sweeps and not any(name.startswith("samples") for name in plain)
    marker = "synthetic_config.json"
    assert {k: v for k, v in with_sweeps.items() if k not in sweeps and k != marker} == \
        {k: v for k, v in plain.items() if k != marker}
    assert "write_sweeps" not in json.loads((roots[0] / marker).read_text())
    assert json.loads((roots[1] / marker).read_text())["write_sweeps"] is True
    # the hashes of the configs before the field existed: the cached data roots stay where they are
    assert (SyntheticConfig().short_hash(), TINY.short_hash()) == ("216c3e9b8e", "40b9e48007")
    assert SWEEPS.short_hash() != TINY.short_hash()
    with pytest.raises(ConfigError, match="write_sweeps must be true or false"):
        SyntheticConfig(write_sweeps="yes")


def to_global(nusc, sd, points: np.ndarray) -> np.ndarray:
    """[3, N] sensor-frame points to global with the devkit's classes (calibrated_sensor, then ego_pose)."""
    cloud = LidarPointCloud(np.vstack([points, np.zeros((1, points.shape[1]))]))
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    cloud.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    cloud.translate(np.array(cs["translation"]))
    cloud.rotate(Quaternion(pose["rotation"]).rotation_matrix)
    cloud.translate(np.array(pose["translation"]))
    return cloud.points[:3]


def box_frame(nusc, ann_token: str, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global points [3, N] in the frame of an annotation's devkit Box, scaled by its half sizes (x along l)."""
    box: Box = nusc.get_box(ann_token)
    local = box.rotation_matrix.T @ (points - box.center[:, None])
    w, l, h = box.wlh
    return local / (np.array([l, w, h])[:, None] / 2), box.center


def test_sweeps_load_with_the_devkit_and_their_points_lie_on_the_boxes_they_were_drawn_from(roots, nusc):
    root = roots[1]
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        path = root / sd["filename"]
        cloud = LidarPointCloud.from_file(str(path))
        raw = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        assert 1000 < raw.shape[0] < 10_000 and np.array_equal(cloud.points.T, raw[:, :4])
        assert raw[:, 4].min() >= 0 and raw[:, 4].max() <= 31 and np.all(raw[:, 4] == np.round(raw[:, 4]))
        assert raw[:, 3].min() >= 0 and raw[:, 3].max() <= 255
        anns = [nusc.get("sample_annotation", t) for t in sample["anns"]]
        # the same stream from the same tables gives the same file, and tells which box each point came from
        again, source = sweep(anns, nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]),
                              nusc.get("ego_pose", sd["ego_pose_token"]),
                              np.random.default_rng([SWEEPS.seed, int(sd["token"], 16)]), with_sources=True)
        assert np.array_equal(again, raw)
        xyz = to_global(nusc, sd, cloud.points[:3])
        sensor = to_global(nusc, sd, np.zeros((3, 1)))[:, 0]
        for index, ann in enumerate(anns):
            mine = source == index
            assert mine.sum() == min(ann["num_lidar_pts"], MAX_OBJECT_POINTS)
            if not mine.any():
                continue
            scaled, _ = box_frame(nusc, ann["token"], xyz[:, mine])
            # inside the box, and on its surface: one coordinate at +-1 (float32 in the sensor frame: ~1e-5 m)
            assert np.abs(scaled).max() <= 1 + 1e-3
            assert np.allclose(np.abs(scaled).max(axis=0), 1.0, atol=1e-3)
            # a face the sensor sees: the point is nearer to the sensor than the box centre along its normal
            face = np.argmax(np.abs(scaled), axis=0)
            box = nusc.get_box(ann["token"])
            normal = box.rotation_matrix[:, face] * np.sign(scaled[face, np.arange(scaled.shape[1])])
            assert np.all(((sensor[:, None] - xyz[:, mine]) * normal).sum(0) > 0)
        # ground and clutter: inside no box's footprint
        free = xyz[:, source == -1]
        assert free.shape[1] > 500 and np.all(free[2] >= -1e-3) and np.all(free[2] <= 3 + 1e-3)
        for ann in anns:
            scaled, _ = box_frame(nusc, ann["token"], free)
            assert not np.any((np.abs(scaled[0]) < 0.999) & (np.abs(scaled[1]) < 0.999))


def test_near_boxes_get_more_points_than_far_ones(roots, nusc):
    """The object points of a sweep follow num_lidar_pts, which falls with the distance to the sensor."""
    counts, distances = [], []
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = np.array(nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2])
        raw = np.fromfile(roots[1] / sd["filename"], dtype=np.float32).reshape(-1, 5)
        xyz = to_global(nusc, sd, raw[:, :3].T.astype(np.float64))
        for token in sample["anns"]:
            ann = nusc.get("sample_annotation", token)
            if ann["num_lidar_pts"] == 0:
                continue
            scaled, centre = box_frame(nusc, token, xyz)
            counts.append(int((np.abs(scaled) <= 1 + 1e-3).all(axis=0).sum()))
            distances.append(float(np.linalg.norm(centre[:2] - pose)))
    counts, distances = np.array(counts), np.array(distances)
    assert counts[distances < 15].mean() > 2 * counts[distances > 40].mean() > 0
