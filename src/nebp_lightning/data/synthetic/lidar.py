"""LIDAR_TOP sweeps of the synthetic world, in the nuScenes `.pcd.bin` layout (`SyntheticConfig.write_sweeps`).

A sweep file is float32, 5 values per point: x, y, z, intensity (0-255), ring index (0-31), in the LIDAR_TOP
sensor frame, what the devkit's `LidarPointCloud.from_file` reads. A sweep is built from the tables alone (the
sample's annotations, its ego_pose and the calibrated_sensor, as written), so its points transformed to global
with those tables land where the annotations are:
- object points: on the faces of every annotated box that look towards the sensor (the sides, the ends and
  the top, drawn in proportion to their area seen from the sensor), min(num_lidar_pts, MAX_OBJECT_POINTS) of
  them, so near objects get more; a box with num_lidar_pts 0 (occluded) gets none;
- ground points: on the plane z = 0 (global), denser near the sensor, none under a box;
- clutter: points from 0 to 3 m above the ground (vegetation, poles), none inside a box's footprint.
The ring index is the beam of a 32-beam sensor (HDL-32E: elevation -30.67 to +10.67 degrees) whose elevation
is nearest to the point's. A sweep's random stream is (seed, its sample_data token), so a sweep depends on
nothing but the world's seed and its own sample.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_OBJECT_POINTS = 150  # points of one box at most: the sweeps stay a few thousand points
GROUND_POINTS = 1200
CLUTTER_POINTS = 300
SENSOR_RANGE = 60.0  # m, ground and clutter radius
RINGS = 32
ELEVATION_MIN, ELEVATION_MAX = np.deg2rad(-30.67), np.deg2rad(10.67)


def quaternion_matrix(q) -> np.ndarray:
    """3 x 3 rotation matrix of a quaternion (w, x, y, z), normalised."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def sensor_to_global(calibrated_sensor: dict, ego_pose: dict) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], t [3]) with p_global = R p_sensor + t, from a calibrated_sensor and an ego_pose record."""
    r_cs, t_cs = quaternion_matrix(calibrated_sensor["rotation"]), np.asarray(calibrated_sensor["translation"], float)
    r_ep, t_ep = quaternion_matrix(ego_pose["rotation"]), np.asarray(ego_pose["translation"], float)
    return r_ep @ r_cs, r_ep @ t_cs + t_ep


def box_faces(annotation: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 6 faces of an annotation's box in global coordinates: centres [6, 3], outward normals [6, 3], the
    two edge vectors spanning each face from its centre [6, 2, 3] (half lengths), areas [6]."""
    rot = quaternion_matrix(annotation["rotation"])
    centre = np.asarray(annotation["translation"], dtype=np.float64)
    w, l, h = (float(s) for s in annotation["size"])
    half = np.array([l, w, h]) / 2  # box axes: x along the heading (length), y (width), z (height)
    axes = rot.T  # rows: the box axes in global
    faces = [(0, 1, 2), (1, 0, 2), (2, 0, 1)]  # (normal axis, two spanning axes)
    centres, normals, spans, areas = [], [], [], []
    for normal_axis, a, b in faces:
        for sign in (1.0, -1.0):
            normals.append(sign * axes[normal_axis])
            centres.append(centre + sign * half[normal_axis] * axes[normal_axis])
            spans.append([half[a] * axes[a], half[b] * axes[b]])
            areas.append(4 * half[a] * half[b])
    return np.array(centres), np.array(normals), np.array(spans), np.array(areas)


def object_points(annotation: dict, sensor_xyz: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """[count, 3] global points on the faces of the box that look towards the sensor."""
    centres, normals, spans, areas = box_faces(annotation)
    towards = sensor_xyz[None, :] - centres
    cos = (normals * towards).sum(1) / np.maximum(np.linalg.norm(towards, axis=1), 1e-9)
    weight = areas * np.clip(cos, 0.0, None)
    if count == 0 or weight.sum() <= 0:
        return np.zeros((0, 3))
    face = rng.choice(6, size=count, p=weight / weight.sum())
    uv = rng.uniform(-1.0, 1.0, size=(count, 2))
    return centres[face] + uv[:, :1] * spans[face, 0] + uv[:, 1:] * spans[face, 1]


def inside_footprint(xy: np.ndarray, annotations: list[dict]) -> np.ndarray:
    """[N] bool: xy [N, 2] inside the ground footprint of any of the boxes."""
    inside = np.zeros(len(xy), dtype=bool)
    for ann in annotations:
        rot = quaternion_matrix(ann["rotation"])
        local = (xy - np.asarray(ann["translation"][:2])) @ rot[:2, :2]  # box frame (heading x, width y)
        w, l = float(ann["size"][0]), float(ann["size"][1])
        inside |= (np.abs(local[:, 0]) <= l / 2) & (np.abs(local[:, 1]) <= w / 2)
    return inside


def ring_index(points_sensor: np.ndarray) -> np.ndarray:
    """[N] float ring index (0..31) of the beam nearest to each sensor-frame point's elevation."""
    elevation = np.arctan2(points_sensor[:, 2], np.linalg.norm(points_sensor[:, :2], axis=1))
    step = (ELEVATION_MAX - ELEVATION_MIN) / (RINGS - 1)
    return np.clip(np.round((elevation - ELEVATION_MIN) / step), 0, RINGS - 1)


def sweep(annotations: list[dict], calibrated_sensor: dict, ego_pose: dict, rng: np.random.Generator,
          with_sources: bool = False):
    """One sweep as float32 [N, 5] (x, y, z, intensity, ring) in the sensor frame (module docstring).

    with_sources: also the annotation index each point was drawn from ([N] int, -1 for ground and clutter).
    """
    rot, trans = sensor_to_global(calibrated_sensor, ego_pose)
    sensor = trans
    parts, sources, intensities = [], [], []
    for index, ann in enumerate(annotations):
        count = min(int(ann["num_lidar_pts"]), MAX_OBJECT_POINTS)
        pts = object_points(ann, sensor, count, rng)
        parts.append(pts)
        sources.append(np.full(len(pts), index))
        intensities.append(rng.uniform(5.0, 120.0, size=len(pts)))
    # ground: radius uniform in [2, range] gives a density falling as 1 / r, like a spinning sensor's rings
    radius = rng.uniform(2.0, SENSOR_RANGE, size=GROUND_POINTS)
    angle = rng.uniform(-np.pi, np.pi, size=GROUND_POINTS)
    ground = np.stack([sensor[0] + radius * np.cos(angle), sensor[1] + radius * np.sin(angle),
                       np.zeros(GROUND_POINTS)], axis=1)
    radius = rng.uniform(3.0, SENSOR_RANGE, size=CLUTTER_POINTS)
    angle = rng.uniform(-np.pi, np.pi, size=CLUTTER_POINTS)
    clutter = np.stack([sensor[0] + radius * np.cos(angle), sensor[1] + radius * np.sin(angle),
                        rng.uniform(0.0, 3.0, size=CLUTTER_POINTS)], axis=1)
    for pts, low, high in ((ground, 0.0, 15.0), (clutter, 1.0, 60.0)):
        pts = pts[~inside_footprint(pts[:, :2], annotations)]
        parts.append(pts)
        sources.append(np.full(len(pts), -1))
        intensities.append(rng.uniform(low, high, size=len(pts)))
    points_global = np.concatenate(parts)
    points_sensor = (points_global - trans) @ rot  # R^T (p - t), row-wise
    cloud = np.concatenate([points_sensor, np.concatenate(intensities)[:, None],
                            ring_index(points_sensor)[:, None]], axis=1).astype(np.float32)
    return (cloud, np.concatenate(sources)) if with_sources else cloud


def write_sweeps(root: Path, tables: dict[str, list[dict]], seed: int) -> int:
    """Write the LIDAR_TOP file of every sample_data record of the tables below root; returns the count."""
    anns: dict[str, list[dict]] = {}
    for ann in tables["sample_annotation"]:
        anns.setdefault(ann["sample_token"], []).append(ann)
    sensors = {r["token"]: r for r in tables["calibrated_sensor"]}
    poses = {r["token"]: r for r in tables["ego_pose"]}
    for folder in {str(Path(sd["filename"]).parent) for sd in tables["sample_data"]}:
        (root / folder).mkdir(parents=True, exist_ok=True)
    for sd in tables["sample_data"]:
        rng = np.random.default_rng([seed, int(sd["token"], 16)])
        cloud = sweep(anns.get(sd["sample_token"], []), sensors[sd["calibrated_sensor_token"]],
                      poses[sd["ego_pose_token"]], rng)
        cloud.tofile(root / sd["filename"])
    return len(tables["sample_data"])
