"""Detector simulation: the detections a LiDAR detector would report for a simulated scene.

The exact model (per key frame; d is an object's distance from the ego vehicle, ROI the square of half
side roi_half_width around the ego position; all knobs are SyntheticConfig fields):

- Every annotated object whose centre lies in the ROI is detected with probability
  p_D(c, d) = clip(detection_prob_near * detection_prob_class[c] - detection_prob_per_m * d, 0, 1),
  or occluded_detection_prob if the annotation has no lidar point (see `detection_prob`).
- A detection carries the object's class with probability 1 - class_confusion_prob, otherwise a
  confusable class (CONFUSABLE). So a class-c object yields a class-c detection with probability
  p_D(c, d) * (1 - class_confusion_prob) (`correct_class_detection_prob`).
- Noise, independent per component: x, y += N(0, s_p(d)^2) with s_p(d) = pos_noise_std_near +
  pos_noise_std_per_m * d; z += N(0, (s_p(d) / 2)^2); vx, vy += N(0, s_v(d)^2) with s_v(d) =
  vel_noise_std_near + vel_noise_std_per_m * d (the velocity is the true instantaneous velocity plus noise);
  each of w, l, h is multiplied by exp(N(0, size_noise_rel^2)); yaw += N(0, yaw_noise_std^2), and turns by
  pi with probability yaw_flip_prob.
- Outliers: with probability outlier_prob a true detection's x, y get extra N(0, outlier_std^2) noise
  (a heavier tail than a Gaussian likelihood models).
- Phantoms: Poisson(phantoms_per_scene) persistent false objects per scene, class by class_mix, placed
  around the ego path, static or slow (velocity N(0, 0.3^2)), alive for phantom_frames_min..max consecutive
  frames, each frame reported with probability phantom_detection_prob with the noise of a true detection,
  a false-alarm score and weak, inconsistent BEV evidence (a fresh signature every frame).
- Scores: true detections Beta(score_true_a, score_true_b), false alarms and duplicates
  Beta(score_false_a, score_false_b) (overlapping distributions).
- A detected object yields in addition, with probability duplicate_prob, a duplicate / ghost of the same
  class at its true position + N(0, duplicate_offset_std^2) per axis, velocity noise as above.
- False alarms: Poisson(clutter_mean[c]) per class and frame, uniform on the ROI, velocity
  N(0, false_alarm_vel_std^2) per component, the class's mean size times exp(N(0, 0.15^2)), uniform yaw.
- Poisson(non_tracking_per_frame) boxes of the non-tracking classes barrier and traffic_cone, uniform on the
  ROI, zero velocity, true-detection scores.
Detections of a sample are shuffled, so their order reveals nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.synthetic.config import SyntheticConfig
from nebp_lightning.data.synthetic.world import CLASS_MOTION, SceneWorld

CONFUSABLE: dict[str, tuple[str, ...]] = {
    "bicycle": ("motorcycle", "pedestrian"),
    "bus": ("truck",),
    "car": ("truck",),
    "motorcycle": ("bicycle",),
    "pedestrian": ("bicycle",),
    "trailer": ("truck", "bus"),
    "truck": ("car", "trailer", "bus"),
}
NON_TRACKING_SIZES: dict[str, tuple[float, float, float]] = {"barrier": (2.5, 0.5, 1.0),
                                                             "traffic_cone": (0.4, 0.4, 1.0)}


def detection_prob(config: SyntheticConfig, cls: str, distance: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """p_D(c, d): probability that an annotated object in the ROI is detected (any class)."""
    p = np.clip(config.detection_prob_near * config.detection_prob_class[cls]
                - config.detection_prob_per_m * np.asarray(distance, dtype=float), 0.0, 1.0)
    return np.where(occluded, config.occluded_detection_prob, p)


def correct_class_detection_prob(config: SyntheticConfig, cls: str, distance: np.ndarray,
                                 occluded: np.ndarray) -> np.ndarray:
    """Probability that an annotated object in the ROI yields a detection of its own class."""
    return detection_prob(config, cls, distance, occluded) * (1.0 - config.class_confusion_prob)


def pos_noise_std(config: SyntheticConfig, distance: np.ndarray) -> np.ndarray:
    return config.pos_noise_std_near + config.pos_noise_std_per_m * np.asarray(distance, dtype=float)


def vel_noise_std(config: SyntheticConfig, distance: np.ndarray) -> np.ndarray:
    return config.vel_noise_std_near + config.vel_noise_std_per_m * np.asarray(distance, dtype=float)


def attribute_name(cls: str, speed: float, parked: bool) -> str:
    """The nuScenes attribute of a tracking-class box from its motion."""
    if cls == "pedestrian":
        return "pedestrian.moving" if speed > 0.3 else "pedestrian.standing"
    if cls in ("bicycle", "motorcycle"):
        return "cycle.without_rider" if parked else "cycle.with_rider"
    if speed > 0.5:
        return "vehicle.moving"
    return "vehicle.parked" if parked else "vehicle.stopped"


def yaw_quaternion(yaw: float) -> list[float]:
    """Rotation quaternion (w, x, y, z) of a heading yaw about the z axis."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


@dataclass
class Emitters:
    """What the BEV renderer draws in one frame: objects and weak, inconsistent false evidence.

    instance [E] global instance index (-1 for false alarms and duplicates); xy [E, 2]; yaw [E];
    wl [E, 2] (width, length); cls [E] index into TRACKING_CLASSES; amplitude [E].
    """

    instance: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    wl: np.ndarray
    cls: np.ndarray
    amplitude: np.ndarray


def _box(xy, z, size, yaw, vel, name, score, attribute) -> dict:
    return {
        "translation": [round(float(xy[0]), 4), round(float(xy[1]), 4), round(float(z), 4)],
        "size": [round(float(s), 4) for s in size],
        "rotation": [round(q, 6) for q in yaw_quaternion(float(yaw))],
        "velocity": [round(float(vel[0]), 4), round(float(vel[1]), 4)],
        "detection_name": name,
        "detection_score": round(float(np.clip(score, 1e-4, 1.0)), 4),
        "attribute_name": attribute,
    }


@dataclass
class Phantom:
    """A persistent false object: reported in frames start..stop-1 (see the module docstring)."""

    cls: str
    xy: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    yaw: float
    start: int
    stop: int


def _phantoms(world: SceneWorld, config: SyntheticConfig, rng: np.random.Generator) -> list[Phantom]:
    num_frames = len(world.times)
    classes = list(config.class_mix)
    mix = np.array([config.class_mix[c] for c in classes], dtype=float)
    out = []
    for _ in range(rng.poisson(config.phantoms_per_scene)):
        cls = str(rng.choice(classes, p=mix / mix.sum()))
        start = int(rng.integers(0, num_frames))
        length = int(rng.integers(config.phantom_frames_min, config.phantom_frames_max + 1))
        xy = world.ego_xy[start] + rng.uniform(-0.8, 0.8, size=2) * config.roi_half_width
        velocity = rng.normal(0.0, 0.3, size=2) if rng.random() < 0.5 else np.zeros(2)
        size = np.array(CLASS_MOTION[cls].size) * np.exp(rng.normal(0.0, 0.1, size=3))
        out.append(Phantom(cls, xy, velocity, size, float(rng.uniform(-np.pi, np.pi)), start,
                           min(num_frames, start + length)))
    return out


def simulate_detections(world: SceneWorld, lidar_pts: np.ndarray, instance_ids: np.ndarray,
                        config: SyntheticConfig, rng: np.random.Generator) -> tuple[list[list[dict]], list[Emitters]]:
    """Detections (official result-box dicts without sample_token) and BEV emitters of every key frame.

    instance_ids [M]: the global instance index of each object (for the appearance signatures).
    """
    roi = config.roi_half_width
    class_index = {c: i for i, c in enumerate(TRACKING_CLASSES)}
    distance = world.distance
    frames: list[list[dict]] = []
    emitters: list[Emitters] = []
    phantoms = _phantoms(world, config, rng)
    for k in range(len(world.times)):
        ego = world.ego_xy[k]
        boxes: list[dict] = []
        evidence: list[tuple] = []  # (instance, xy, yaw, wl, class index, amplitude) per emitter

        def false_evidence(xy, yaw, size, name):
            evidence.append((-1, xy, yaw, size[:2], class_index[name], rng.uniform(0.2, 0.6)))

        for o in np.flatnonzero(world.annotated[k]):
            cls, d, pts = world.classes[o], distance[k, o], lidar_pts[k, o]
            evidence.append((instance_ids[o], world.xy[k, o], world.yaw[k, o], world.size[o, :2],
                             class_index[cls], 0.1 if pts == 0 else 0.35 + 0.65 * (1.0 - np.exp(-pts / 50.0))))
            if np.any(np.abs(world.xy[k, o] - ego) > roi):
                continue
            if rng.random() >= detection_prob(config, cls, d, world.occluded[k, o]):
                continue
            name = cls
            if rng.random() < config.class_confusion_prob:
                name = str(rng.choice(CONFUSABLE[cls]))
            s_p, s_v = pos_noise_std(config, d), vel_noise_std(config, d)
            xy = world.xy[k, o] + rng.normal(0.0, s_p, size=2)
            if rng.random() < config.outlier_prob:
                xy = xy + rng.normal(0.0, config.outlier_std, size=2)
            z = world.size[o, 2] / 2 + rng.normal(0.0, s_p / 2)
            vel = world.velocity[k, o] + rng.normal(0.0, s_v, size=2)
            size = world.size[o] * np.exp(rng.normal(0.0, config.size_noise_rel, size=3))
            yaw = world.yaw[k, o] + rng.normal(0.0, config.yaw_noise_std)
            if rng.random() < config.yaw_flip_prob:
                yaw += np.pi
            speed = float(np.linalg.norm(world.velocity[k, o]))
            attribute = attribute_name(name, speed, bool(world.parked[o]))
            boxes.append(_box(xy, z, size, yaw, vel, name, rng.beta(config.score_true_a, config.score_true_b),
                              attribute))
            if rng.random() < config.duplicate_prob:
                dup_xy = world.xy[k, o] + rng.normal(0.0, config.duplicate_offset_std, size=2)
                dup_vel = world.velocity[k, o] + rng.normal(0.0, s_v, size=2)
                boxes.append(_box(dup_xy, z, size, yaw, dup_vel, name,
                                  rng.beta(config.score_false_a, config.score_false_b), attribute))
                false_evidence(dup_xy, yaw, size, name)

        for cls in TRACKING_CLASSES:
            for _ in range(rng.poisson(config.clutter_mean[cls])):
                xy = ego + rng.uniform(-roi, roi, size=2)
                size = np.array(CLASS_MOTION[cls].size) * np.exp(rng.normal(0.0, 0.15, size=3))
                yaw = rng.uniform(-np.pi, np.pi)
                vel = rng.normal(0.0, config.false_alarm_vel_std, size=2)
                boxes.append(_box(xy, size[2] / 2, size, yaw, vel, cls,
                                  rng.beta(config.score_false_a, config.score_false_b),
                                  attribute_name(cls, float(np.linalg.norm(vel)), False)))
                false_evidence(xy, yaw, size, cls)

        for phantom in phantoms:
            if not phantom.start <= k < phantom.stop or rng.random() >= config.phantom_detection_prob:
                continue
            true_xy = phantom.xy + phantom.velocity * (world.times[k] - world.times[phantom.start])
            d = float(np.linalg.norm(true_xy - ego))
            if np.any(np.abs(true_xy - ego) > roi):
                continue
            xy = true_xy + rng.normal(0.0, pos_noise_std(config, d), size=2)
            vel = phantom.velocity + rng.normal(0.0, vel_noise_std(config, d), size=2)
            size = phantom.size * np.exp(rng.normal(0.0, config.size_noise_rel, size=3))
            yaw = phantom.yaw + rng.normal(0.0, config.yaw_noise_std)
            boxes.append(_box(xy, size[2] / 2, size, yaw, vel, phantom.cls,
                              rng.beta(config.score_false_a, config.score_false_b),
                              attribute_name(phantom.cls, float(np.linalg.norm(vel)), False)))
            false_evidence(xy, yaw, size, phantom.cls)

        for _ in range(rng.poisson(config.non_tracking_per_frame)):
            name = str(rng.choice(list(NON_TRACKING_SIZES)))
            size = np.array(NON_TRACKING_SIZES[name]) * np.exp(rng.normal(0.0, 0.1, size=3))
            boxes.append(_box(ego + rng.uniform(-roi, roi, size=2), size[2] / 2, size, rng.uniform(-np.pi, np.pi),
                              (0.0, 0.0), name, rng.beta(config.score_true_a, config.score_true_b), ""))

        frames.append([boxes[i] for i in rng.permutation(len(boxes))])
        inst, xy, yaw, wl, cls, amp = zip(*evidence) if evidence else ((),) * 6
        emitters.append(Emitters(
            instance=np.array(inst, dtype=np.int32), xy=np.array(xy, dtype=float).reshape(-1, 2),
            yaw=np.array(yaw, dtype=float), wl=np.array(wl, dtype=float).reshape(-1, 2),
            cls=np.array(cls, dtype=np.int8), amplitude=np.array(amp, dtype=float),
        ))
    return frames, emitters
