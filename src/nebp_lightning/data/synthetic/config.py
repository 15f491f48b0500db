"""SyntheticConfig: every knob of the synthetic world, the detector simulation and the BEV renderer.

The detector knobs are the ground truth that the parameter estimator must recover from the train split;
the exact model they enter is documented in `nebp_lightning.data.synthetic.detector`.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.errors import ConfigError


def _per_class(**values: float) -> Any:
    return field(default_factory=lambda: dict(values))


@dataclass(frozen=True)
class SyntheticConfig:
    """The synthetic nuScenes-format data set (plain fields, so a Hydra config can fill it).

    World: num_train_scenes + num_val_scenes + num_test_scenes scenes of scene_seconds at keyframe_hz (the
    test scenes are the held-out split that no checkpoint selection sees); objects_per_scene is
    the Poisson mean of the number of annotated instances of a scene, split over the classes by class_mix
    (normalised). parked_fraction: share of vehicles and bicycles that never move; stop_go_fraction: share of
    the moving objects that stop and start again; annotation_range: objects farther than this from the ego
    vehicle (m) are not annotated; occlusion_per_m: probability per metre of distance that an annotation is
    occluded (0 lidar points).

    Detector (see detector.py for the exact model): detection_prob_near, detection_prob_class,
    detection_prob_per_m, occluded_detection_prob, class_confusion_prob; pos/vel noise std at 0 m and its
    growth per metre; size_noise_rel, yaw_noise_std, yaw_flip_prob; outlier_prob, outlier_std (a share of
    true detections is displaced by extra N(0, outlier_std^2) per axis: heavier tails than BP's Gaussian);
    clutter_mean (false alarms per frame in the ROI, per class), false_alarm_vel_std; duplicate_prob,
    duplicate_offset_std; phantoms_per_scene (Poisson mean of persistent false objects of a scene, each
    reported with phantom_detection_prob for phantom_frames_min..max consecutive frames: what a LiDAR detector
    does with a bush or a reflection); score Beta parameters;
    non_tracking_per_frame (barrier / traffic_cone boxes the loader must ignore); roi_half_width (m).

    BEV: bev_patch_size cells of bev_resolution m; bev_shape_channels C_s and bev_heat_channels C_h, the widths
    of the rendered maps (64 and 32 by default; the heat layout of C_h is `data.bev.synthetic_heat_layout`, at
    least 8 channels); signature_drift_per_s (rad/s the appearance signature
    turns), signature_noise (per-frame noise std per channel, signature channels have unit std),
    heat_noise, bev_background_noise (std per channel of the background field).

    split_streams: false (the default): scene i of the world comes from the random stream (seed, i), train
    first, then val, then test, so changing num_train_scenes or num_val_scenes changes the later splits'
    scenes. true: scene p of each split comes from its own stream (seed, split, p) and each split's
    instances draw their BEV signatures from their own stream, so each split can grow or shrink without
    changing another (its scenes are then other scenes than with false).

    write_sweeps: also write the LIDAR_TOP sweep file that every sample_data record names
    (`samples/LIDAR_TOP/*.pcd.bin`, nuScenes layout; see `nebp_lightning.data.synthetic.lidar`); false (the
    default) leaves the data root, its hash and every file as without the field.
    """

    seed: int = 0
    version: str = "v1.0-synthetic"
    num_train_scenes: int = 16
    num_val_scenes: int = 4
    num_test_scenes: int = 8
    scene_seconds: float = 20.0
    keyframe_hz: float = 2.0
    objects_per_scene: float = 32.0
    class_mix: dict[str, float] = _per_class(
        bicycle=0.06, bus=0.03, car=0.45, motorcycle=0.04, pedestrian=0.28, trailer=0.04, truck=0.10
    )
    parked_fraction: float = 0.3
    stop_go_fraction: float = 0.3
    ego_speed: float = 8.0
    annotation_range: float = 70.0
    occlusion_per_m: float = 0.0015

    roi_half_width: float = 54.0
    detection_prob_near: float = 0.95
    detection_prob_class: dict[str, float] = _per_class(
        bicycle=0.85, bus=1.0, car=1.0, motorcycle=0.9, pedestrian=0.92, trailer=0.92, truck=0.97
    )
    detection_prob_per_m: float = 0.003
    occluded_detection_prob: float = 0.1
    class_confusion_prob: float = 0.03
    pos_noise_std_near: float = 0.12
    pos_noise_std_per_m: float = 0.006
    vel_noise_std_near: float = 0.3
    vel_noise_std_per_m: float = 0.012
    size_noise_rel: float = 0.06
    yaw_noise_std: float = 0.08
    yaw_flip_prob: float = 0.03
    clutter_mean: dict[str, float] = _per_class(
        bicycle=0.5, bus=0.3, car=3.0, motorcycle=0.5, pedestrian=2.5, trailer=0.3, truck=1.0
    )
    false_alarm_vel_std: float = 1.5
    duplicate_prob: float = 0.05
    duplicate_offset_std: float = 1.0
    outlier_prob: float = 0.08
    outlier_std: float = 1.2
    phantoms_per_scene: float = 8.0
    phantom_detection_prob: float = 0.75
    phantom_frames_min: int = 6
    phantom_frames_max: int = 30
    score_true_a: float = 4.0
    score_true_b: float = 2.0
    score_false_a: float = 2.0
    score_false_b: float = 4.0
    non_tracking_per_frame: float = 3.0

    bev_patch_size: int = 8
    bev_resolution: float = 0.5
    signature_drift_per_s: float = 0.05
    signature_noise: float = 0.5
    heat_noise: float = 0.2
    bev_background_noise: float = 0.3
    split_streams: bool = False
    bev_shape_channels: int = 64
    bev_heat_channels: int = 32
    write_sweeps: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.split_streams, bool):
            raise ConfigError(f"SyntheticConfig.split_streams must be true or false, got {self.split_streams!r}")
        if not isinstance(self.write_sweeps, bool):
            raise ConfigError(f"SyntheticConfig.write_sweeps must be true or false, got {self.write_sweeps!r}")
        if self.split_streams and max(self.num_train_scenes, self.num_val_scenes, self.num_test_scenes) >= 1000:
            raise ConfigError("SyntheticConfig.split_streams: at most 999 scenes per split (scene names "
                              "synth-<split><position>)")
        for name in ("class_mix", "detection_prob_class", "clutter_mean"):
            values = {str(k): float(v) for k, v in dict(getattr(self, name)).items()}
            missing = sorted(set(TRACKING_CLASSES) - set(values))
            unknown = sorted(set(values) - set(TRACKING_CLASSES))
            if missing or unknown:
                raise ConfigError(f"SyntheticConfig.{name}: missing classes {missing}, unknown classes {unknown}")
            if any(not math.isfinite(v) or v < 0 for v in values.values()):
                raise ConfigError(f"SyntheticConfig.{name} must be finite and non-negative, got {values}")
            object.__setattr__(self, name, dict(sorted(values.items())))
        if sum(self.class_mix.values()) <= 0:
            raise ConfigError("SyntheticConfig.class_mix must have a positive entry")
        for name in ("num_train_scenes", "num_val_scenes", "num_test_scenes", "bev_patch_size", "seed", "phantom_frames_min",
                     "phantom_frames_max", "bev_shape_channels", "bev_heat_channels"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ConfigError(f"SyntheticConfig.{name} must be a non-negative integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.bev_patch_size < 1:
            raise ConfigError(f"SyntheticConfig.bev_patch_size must be at least 1, got {self.bev_patch_size}")
        if self.bev_shape_channels < 1:
            raise ConfigError(f"SyntheticConfig.bev_shape_channels must be at least 1, got {self.bev_shape_channels}")
        if self.bev_heat_channels < len(TRACKING_CLASSES) + 1:
            raise ConfigError(f"SyntheticConfig.bev_heat_channels={self.bev_heat_channels}: the synthetic heat map "
                              f"needs at least {len(TRACKING_CLASSES) + 1} channels (one per tracking class and one "
                              f"objectness)")
        for name in ("scene_seconds", "keyframe_hz", "roi_half_width", "annotation_range", "bev_resolution"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"SyntheticConfig.{name} must be positive, got {getattr(self, name)!r}")
        if self.phantom_frames_min < 1 or self.phantom_frames_max < self.phantom_frames_min:
            raise ConfigError(f"SyntheticConfig: need 1 <= phantom_frames_min <= phantom_frames_max, got "
                              f"{self.phantom_frames_min}, {self.phantom_frames_max}")
        for name in ("outlier_std", "phantoms_per_scene"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"SyntheticConfig.{name} must be non-negative, got {getattr(self, name)!r}")
        for name in ("detection_prob_near", "occluded_detection_prob", "class_confusion_prob", "yaw_flip_prob",
                     "duplicate_prob", "parked_fraction", "stop_go_fraction", "outlier_prob",
                     "phantom_detection_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"SyntheticConfig.{name} must lie in [0, 1], got {getattr(self, name)!r}")
        if self.num_frames < 2:
            raise ConfigError(f"SyntheticConfig: scene_seconds * keyframe_hz must give at least 2 key frames, "
                              f"got {self.num_frames}")

    @property
    def num_frames(self) -> int:
        """Key frames per scene."""
        return int(round(self.scene_seconds * self.keyframe_hz))

    @property
    def frame_interval(self) -> float:
        return 1.0 / self.keyframe_hz

    def short_hash(self) -> str:
        """10 hex digits identifying the config (and the generator's format version)."""
        from nebp_lightning.data.synthetic import GENERATOR_VERSION

        fields_ = asdict(self)
        # A field at its default is left out: the hash of every data root generated before the field existed
        for name, default in (("split_streams", False), ("bev_shape_channels", 64), ("bev_heat_channels", 32)):
            if fields_[name] == default:
                del fields_[name]
        if not self.write_sweeps:
            del fields_["write_sweeps"]
        text = json.dumps({"generator": GENERATOR_VERSION, **fields_}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:10]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "SyntheticConfig") -> "SyntheticConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown SyntheticConfig field(s) {unknown}")
        return cls(**values)
