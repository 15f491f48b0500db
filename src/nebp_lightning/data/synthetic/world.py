"""The synthetic world of one scene: an ego vehicle driving and objects of the 7 tracking classes moving.

Motion is simulated at SUBSTEPS steps per key frame with a unicycle model (position, heading, speed) whose
yaw rate and target speed change in random manoeuvre segments: vehicles drive straight or turn and
accelerate towards a cruise speed, some are parked (speed 0 throughout), some stop and start again;
pedestrians walk slowly and change heading often. Positions are smooth, so velocities derived from
consecutive annotations (as the devkit does) agree with the simulated velocities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.synthetic.config import SyntheticConfig

SUBSTEPS = 5


@dataclass(frozen=True)
class ClassMotion:
    """Class-typical size (w, l, h; nuScenes means) and motion."""

    size: tuple[float, float, float]
    cruise_speed: float  # m/s
    max_accel: float  # m/s^2
    turn_rate: float  # typical |yaw rate| of a turn, rad/s
    straight_prob: float  # probability that a manoeuvre segment is straight
    segment_seconds: float  # mean duration of a manoeuvre segment
    can_park: bool


CLASS_MOTION: dict[str, ClassMotion] = {
    "bicycle": ClassMotion((0.6, 1.7, 1.3), 4.0, 1.0, 0.3, 0.6, 4.0, True),
    "bus": ClassMotion((2.9, 11.0, 3.5), 7.0, 1.2, 0.15, 0.8, 6.0, False),
    "car": ClassMotion((1.95, 4.6, 1.7), 9.0, 2.5, 0.25, 0.7, 4.0, True),
    "motorcycle": ClassMotion((0.8, 2.1, 1.5), 10.0, 3.0, 0.3, 0.7, 4.0, True),
    "pedestrian": ClassMotion((0.7, 0.7, 1.8), 1.3, 1.0, 0.6, 0.4, 2.5, False),
    "trailer": ClassMotion((2.9, 12.0, 3.9), 7.0, 1.0, 0.12, 0.8, 6.0, True),
    "truck": ClassMotion((2.5, 7.0, 2.9), 8.0, 1.5, 0.18, 0.75, 5.0, True),
}


@dataclass
class SceneWorld:
    """One simulated scene, sampled at its K key frames (M objects, all arrays numpy).

    times [K] s from the scene start; ego_xy [K, 2], ego_yaw [K]; classes [M] tracking class names;
    size [M, 3] (w, l, h); xy [K, M, 2], yaw [K, M], velocity [K, M, 2]; parked [M];
    annotated [K, M] (alive and within annotation range); occluded [K, M] (annotated but without lidar points).
    """

    times: np.ndarray
    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    classes: list[str]
    size: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    parked: np.ndarray
    annotated: np.ndarray
    occluded: np.ndarray

    @property
    def distance(self) -> np.ndarray:
        """[K, M] distance of every object from the ego vehicle (m)."""
        return np.linalg.norm(self.xy - self.ego_xy[:, None, :], axis=-1)

    @property
    def speed(self) -> np.ndarray:
        return np.linalg.norm(self.velocity, axis=-1)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _simulate_ego(config: SyntheticConfig, rng: np.random.Generator, steps: int, dt: float):
    """Ego path: straight segments and turns at about ego_speed, starting somewhere in a 300 m world."""
    xy = np.zeros((steps, 2))
    yaw = np.zeros(steps)
    xy[0] = rng.uniform(-150.0, 150.0, size=2)
    yaw[0] = rng.uniform(-np.pi, np.pi)
    speed = config.ego_speed * rng.uniform(0.7, 1.2)
    yaw_rate, timer = 0.0, 0.0
    for s in range(1, steps):
        if timer <= 0.0:
            turning = rng.random() < 0.35
            yaw_rate = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.25) if turning else 0.0
            timer = rng.uniform(2.0, 5.0) if turning else rng.uniform(3.0, 8.0)
        timer -= dt
        yaw[s] = yaw[s - 1] + yaw_rate * dt
        xy[s] = xy[s - 1] + speed * dt * np.array([np.cos(yaw[s]), np.sin(yaw[s])])
    return xy, yaw


def _simulate_objects(classes: list[str], xy0: np.ndarray, yaw0: np.ndarray, parked: np.ndarray,
                      stop_go: np.ndarray, rng: np.random.Generator, steps: int, dt: float):
    """Unicycle motion of M objects with random manoeuvre segments; returns xy, yaw, velocity per step."""
    m = len(classes)
    motion = [CLASS_MOTION[c] for c in classes]
    cruise = np.array([mo.cruise_speed for mo in motion]) * rng.uniform(0.7, 1.25, size=m)
    accel = np.array([mo.max_accel for mo in motion])
    turn = np.array([mo.turn_rate for mo in motion])
    straight = np.array([mo.straight_prob for mo in motion])
    seg = np.array([mo.segment_seconds for mo in motion])
    is_ped = np.array([c == "pedestrian" for c in classes])
    standing = is_ped & (rng.random(m) < 0.2)

    xy = np.zeros((steps, m, 2))
    yaw = np.zeros((steps, m))
    vel = np.zeros((steps, m, 2))
    pos, heading = xy0.copy(), yaw0.copy()
    speed = np.where(parked | standing, 0.0, cruise * rng.uniform(0.5, 1.0, size=m))
    yaw_rate = np.zeros(m)
    target = speed.copy()
    timer = rng.exponential(seg)
    for s in range(steps):
        if s > 0:
            renew = timer <= 0.0
            if renew.any():
                n = int(renew.sum())
                turning = rng.random(n) > straight[renew]
                yaw_rate[renew] = np.where(turning, rng.normal(0.0, 1.0, n) * turn[renew], 0.0)
                stop = stop_go[renew] & (rng.random(n) < 0.35)
                target[renew] = np.where(stop, 0.0, cruise[renew] * rng.uniform(0.7, 1.2, n))
                timer[renew] = rng.exponential(seg[renew]) + 1.0
            target[parked | standing] = 0.0
            timer -= dt
            speed = np.maximum(speed + np.clip(target - speed, -accel * dt, accel * dt), 0.0)
            # Vehicles cannot turn on the spot; pedestrians can.
            steer = np.where(is_ped, 1.0, np.minimum(1.0, speed / 3.0))
            heading = _wrap(heading + yaw_rate * steer * dt)
            pos = pos + speed[:, None] * dt * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        xy[s], yaw[s] = pos, heading
        vel[s] = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return xy, yaw, vel


def _place_objects(classes: list[str], ego_xy: np.ndarray, ego_yaw: np.ndarray, parked: np.ndarray,
                   rng: np.random.Generator):
    """Initial positions along the ego path: traffic in lanes with or against the ego, cross traffic,
    parked vehicles at the roadside, pedestrians on sidewalks."""
    m = len(classes)
    idx = rng.integers(0, len(ego_xy), size=m)
    base, heading = ego_xy[idx], ego_yaw[idx]
    forward = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    left = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    along = rng.uniform(-60.0, 60.0, size=m)
    lateral = np.empty(m)
    yaw0 = np.empty(m)
    for o, c in enumerate(classes):
        u = rng.random()
        if c == "pedestrian":
            lateral[o] = rng.choice([-1.0, 1.0]) * rng.uniform(6.0, 30.0)
            yaw0[o] = rng.uniform(-np.pi, np.pi)
        elif parked[o]:
            lateral[o] = rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 35.0)
            yaw0[o] = heading[o] + rng.choice([0.0, np.pi / 2, np.pi]) + rng.normal(0.0, 0.1)
        elif u < 0.5:  # with the ego vehicle
            lateral[o] = rng.choice([0.0, 3.5, -3.5]) + rng.normal(0.0, 0.3)
            yaw0[o] = heading[o] + rng.normal(0.0, 0.05)
        elif u < 0.8:  # oncoming
            lateral[o] = rng.uniform(3.0, 8.0) + rng.normal(0.0, 0.3)
            yaw0[o] = heading[o] + np.pi + rng.normal(0.0, 0.05)
        else:  # cross traffic
            lateral[o] = rng.uniform(-40.0, 40.0)
            yaw0[o] = heading[o] + rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.normal(0.0, 0.1)
    xy0 = base + along[:, None] * forward + lateral[:, None] * left
    return xy0, _wrap(yaw0)


def simulate_scene(config: SyntheticConfig, rng: np.random.Generator) -> SceneWorld:
    """Simulate one scene: ego path, objects with births and deaths, annotation and occlusion masks.

    Objects are drawn until Poisson(objects_per_scene) of them (at least 3) are annotated in some key frame.
    """
    k = config.num_frames
    dt = config.frame_interval / SUBSTEPS
    steps = (k - 1) * SUBSTEPS + 1
    ego_xy_all, ego_yaw_all = _simulate_ego(config, rng, steps, dt)
    key = np.arange(k) * SUBSTEPS
    ego_xy, ego_yaw = ego_xy_all[key], ego_yaw_all[key]
    times = np.arange(k) * config.frame_interval

    wanted = max(3, int(rng.poisson(config.objects_per_scene)))
    names = list(config.class_mix)
    mix = np.array([config.class_mix[c] for c in names])
    mix = mix / mix.sum()
    kept: list[dict] = []
    for _attempt in range(20):
        m = 2 * (wanted - len(kept)) + 4
        classes = [names[i] for i in rng.choice(len(names), size=m, p=mix)]
        can_park = np.array([CLASS_MOTION[c].can_park for c in classes])
        parked = can_park & (rng.random(m) < config.parked_fraction)
        stop_go = ~parked & (rng.random(m) < config.stop_go_fraction)
        xy0, yaw0 = _place_objects(classes, ego_xy_all, ego_yaw_all, parked, rng)
        xy, yaw, vel = _simulate_objects(classes, xy0, yaw0, parked, stop_go, rng, steps, dt)
        xy, yaw, vel = xy[key], yaw[key], vel[key]
        # Births and deaths: 20 % are born inside the scene, 20 % die inside it (at least 4 s alive).
        alive = np.ones((k, m), dtype=bool)
        u = rng.random(m)
        min_frames = int(4 * config.keyframe_hz)
        for o in range(m):
            if u[o] < 0.2 and k > min_frames:
                alive[: rng.integers(1, k - min_frames + 1), o] = False
            elif u[o] < 0.4 and k > min_frames:
                alive[rng.integers(min_frames, k):, o] = False
        distance = np.linalg.norm(xy - ego_xy[:, None, :], axis=-1)
        annotated = alive & (distance <= config.annotation_range)
        jitter = rng.lognormal(0.0, 0.08, size=(m, 3))
        for o in np.flatnonzero(annotated.any(axis=0)):
            if len(kept) == wanted:
                break
            kept.append(dict(cls=classes[o], size=np.array(CLASS_MOTION[classes[o]].size) * jitter[o],
                             xy=xy[:, o], yaw=yaw[:, o], vel=vel[:, o], parked=parked[o],
                             annotated=annotated[:, o], distance=distance[:, o]))
        if len(kept) == wanted:
            break
    distance = np.stack([o["distance"] for o in kept], axis=1)
    annotated = np.stack([o["annotated"] for o in kept], axis=1)
    occluded = annotated & (rng.random(distance.shape) < np.clip(config.occlusion_per_m * distance, 0.0, 1.0))
    return SceneWorld(
        times=times, ego_xy=ego_xy, ego_yaw=ego_yaw, classes=[o["cls"] for o in kept],
        size=np.stack([o["size"] for o in kept]), xy=np.stack([o["xy"] for o in kept], axis=1),
        yaw=np.stack([o["yaw"] for o in kept], axis=1), velocity=np.stack([o["vel"] for o in kept], axis=1),
        parked=np.array([o["parked"] for o in kept]), annotated=annotated, occluded=occluded,
    )


assert set(CLASS_MOTION) == set(TRACKING_CLASSES)


def point_counts(world: SceneWorld, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """[K, M] num_lidar_pts and num_radar_pts of the annotations (0 where not annotated).

    Lidar points fall with the square of the distance and grow with the box's side face; occluded boxes
    have none. Radar sees vehicles only; some occluded vehicles keep a radar point, the other occluded boxes
    have 0 lidar and 0 radar points (the devkit drops those from the ground truth).
    """
    d = world.distance
    face = np.maximum(world.size[:, 0], world.size[:, 1]) * world.size[:, 2]
    lidar = np.maximum(rng.poisson(20000.0 * face[None, :] / (d + 2.0) ** 2), 1)
    vehicle = np.array([c not in ("pedestrian", "bicycle") for c in world.classes])[None, :]
    radar = np.where(vehicle, rng.poisson(4.0 * np.exp(-d / 60.0)), 0)
    radar = np.where(world.occluded, np.where(vehicle, rng.poisson(0.3, size=d.shape), 0), radar)
    lidar = np.where(world.occluded, 0, lidar)
    return np.where(world.annotated, lidar, 0), np.where(world.annotated, radar, 0)
