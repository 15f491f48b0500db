"""Write simulated scenes as a nuScenes data root: the 13 tables, splits.json, detection results, BEV world.

Tokens are 32 hex digits derived from the seed and the record's place, so a data root is a pure function
of its SyntheticConfig.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from nebp_lightning.data.synthetic.config import SyntheticConfig
from nebp_lightning.data.synthetic.detector import Emitters, attribute_name, yaw_quaternion

CATEGORIES = {  # nuScenes category name -> tracking class (None: present in the taxonomy, never annotated)
    "vehicle.bicycle": "bicycle", "vehicle.bus.rigid": "bus", "vehicle.car": "car",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian", "vehicle.trailer": "trailer", "vehicle.truck": "truck",
    "movable_object.barrier": None, "movable_object.trafficcone": None,
}
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
MAP_FILE = "maps/synthetic-world.png"
BASE_TIMESTAMP_US = 1_533_000_000_000_000


class Tokens:
    """Deterministic 32-hex-digit tokens from the seed and a record's path."""

    def __init__(self, seed: int):
        self.seed = seed

    def __call__(self, *parts: object) -> str:
        return hashlib.md5("/".join([str(self.seed), *map(str, parts)]).encode()).hexdigest()


def scene_name(index: int) -> str:
    return f"synth-{index:04d}"


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """np.savez_compressed with fixed zip time stamps, so equal arrays give byte-identical files."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, value in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, buffer.getvalue())


def _r(values, digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in values]


class DataRootWriter:
    """Collects the records of all scenes, then writes them (`add_scene` per scene, then `write`)."""

    def __init__(self, config: SyntheticConfig):
        self.config = config
        self.token = Tokens(config.seed)
        self.tables: dict[str, list[dict]] = {name: [] for name in (
            "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
            "log", "map", "scene", "sample", "sample_data", "sample_annotation")}
        self.results: dict[str, dict[str, list[dict]]] = {}
        self.splits: dict[str, list[str]] = {}
        self.bev_samples: list[str] = []
        self.bev_times: list[float] = []
        self.bev_emitters: list[Emitters] = []
        self._static_tables()

    def _static_tables(self) -> None:
        t = self.tables
        for name in CATEGORIES:
            t["category"].append({"token": self.token("category", name), "name": name, "description": name})
        for name in ATTRIBUTES:
            t["attribute"].append({"token": self.token("attribute", name), "name": name, "description": name})
        for token, level in VISIBILITY:
            t["visibility"].append({"token": token, "level": level, "description": f"visibility {level}"})
        t["sensor"].append({"token": self.token("sensor", "LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"})

    def add_scene(self, index: int, split: str, world, lidar_pts: np.ndarray, radar_pts: np.ndarray,
                  detections: list[list[dict]], emitters: list[Emitters], rng: np.random.Generator) -> None:
        t, tok, name = self.tables, self.token, scene_name(index)
        log_token, scene_token, cs_token = tok(name, "log"), tok(name, "scene"), tok(name, "calibrated_sensor")
        t["log"].append({"token": log_token, "logfile": f"{name}-log", "vehicle": "synthetic-ego",
                         "date_captured": "2018-08-01", "location": "synthetic-world"})
        t["calibrated_sensor"].append({"token": cs_token, "sensor_token": tok("sensor", "LIDAR_TOP"),
                                       "translation": [0.943713, 0.0, 1.84023],
                                       "rotation": [0.7071068, 0.0, 0.0, -0.7071068], "camera_intrinsic": []})
        num_frames = len(world.times)
        samples = [tok(name, "sample", k) for k in range(num_frames)]
        t["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": num_frames,
                           "first_sample_token": samples[0], "last_sample_token": samples[-1], "name": name,
                           "description": "synthetic scene"})
        results = self.results.setdefault(split, {})
        self.splits.setdefault(split, []).append(name)
        for k, sample in enumerate(samples):
            stamp = BASE_TIMESTAMP_US + index * 3_600_000_000 + int(round(world.times[k] * 1e6))
            prev, nxt = (samples[k - 1] if k else ""), (samples[k + 1] if k + 1 < num_frames else "")
            t["sample"].append({"token": sample, "timestamp": stamp, "prev": prev, "next": nxt,
                                "scene_token": scene_token})
            sd, pose = tok(name, "sample_data", k), tok(name, "ego_pose", k)
            t["ego_pose"].append({"token": pose, "timestamp": stamp,
                                  "rotation": _r(yaw_quaternion(world.ego_yaw[k]), 6),
                                  "translation": _r([*world.ego_xy[k], 0.0])})
            t["sample_data"].append({
                "token": sd, "sample_token": sample, "ego_pose_token": pose, "calibrated_sensor_token": cs_token,
                "timestamp": stamp, "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
                "filename": f"samples/LIDAR_TOP/{name}__LIDAR_TOP__{stamp}.pcd.bin",
                "prev": tok(name, "sample_data", k - 1) if k else "",
                "next": tok(name, "sample_data", k + 1) if k + 1 < num_frames else "",
            })
            results[sample] = [{"sample_token": sample, **box} for box in detections[k]]
            self.bev_samples.append(sample)
            self.bev_times.append(float(world.times[k]))
            self.bev_emitters.append(emitters[k])
        self._add_instances(name, world, samples, lidar_pts, radar_pts, rng)

    def _add_instances(self, name: str, world, samples: list[str], lidar_pts, radar_pts, rng) -> None:
        t, tok = self.tables, self.token
        attribute_token = {a: tok("attribute", a) for a in ATTRIBUTES}
        for o, cls in enumerate(world.classes):
            frames = np.flatnonzero(world.annotated[:, o])
            if cls == "pedestrian":
                category = "human.pedestrian.child" if rng.random() < 0.1 else "human.pedestrian.adult"
            else:
                category = next(c for c, tc in CATEGORIES.items() if tc == cls)
            instance = tok(name, "instance", o)
            anns = [tok(name, "sample_annotation", o, k) for k in frames]
            t["instance"].append({"token": instance, "category_token": tok("category", category),
                                  "nbr_annotations": len(anns), "first_annotation_token": anns[0],
                                  "last_annotation_token": anns[-1]})
            for n, k in enumerate(frames):
                lidar, radar = int(lidar_pts[k, o]), int(radar_pts[k, o])
                visibility = "1" if lidar == 0 else ("4" if lidar > 50 else ("3" if lidar > 15 else "2"))
                speed = float(np.linalg.norm(world.velocity[k, o]))
                attributes = [] if lidar == 0 else [attribute_token[attribute_name(cls, speed, bool(world.parked[o]))]]
                t["sample_annotation"].append({
                    "token": anns[n], "sample_token": samples[k], "instance_token": instance,
                    "visibility_token": visibility, "attribute_tokens": attributes,
                    "translation": _r([*world.xy[k, o], world.size[o, 2] / 2]), "size": _r(world.size[o]),
                    "rotation": _r(yaw_quaternion(world.yaw[k, o]), 6),
                    "prev": anns[n - 1] if n else "", "next": anns[n + 1] if n + 1 < len(anns) else "",
                    "num_lidar_pts": lidar, "num_radar_pts": radar,
                })

    def write(self, root: Path, detection_files: dict[str, str],
              signatures: list[tuple[int, np.random.Generator]]) -> None:
        """Write every file below root (which must exist); detection_files: split -> file name; signatures:
        (number of instances, random stream) blocks, in instance order, for the BEV appearance signatures."""
        c = self.config
        self.tables["map"].append({"token": self.token("map"), "category": "semantic_prior", "filename": MAP_FILE,
                                   "log_tokens": [log["token"] for log in self.tables["log"]]})
        table_dir = root / c.version
        table_dir.mkdir(parents=True, exist_ok=True)
        for table, records in self.tables.items():
            (table_dir / f"{table}.json").write_text(json.dumps(records))
        (table_dir / "splits.json").write_text(json.dumps(self.splits, indent=1))
        (root / "maps").mkdir(exist_ok=True)
        (root / MAP_FILE).write_bytes(b"")
        (root / "detections").mkdir(exist_ok=True)
        meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                "use_external": False, "detector": "nebp_lightning.data.synthetic"}
        for split, results in self.results.items():
            (root / "detections" / detection_files[split]).write_text(json.dumps({"meta": meta, "results": results}))
        self._write_bev(root / "bev" / "world.npz", signatures)
        if c.write_sweeps:
            from nebp_lightning.data.synthetic.lidar import write_sweeps

            write_sweeps(root, self.tables, c.seed)

    def _write_bev(self, path: Path, signatures: list[tuple[int, np.random.Generator]]) -> None:
        """The compact world file SyntheticBev renders from (format in nebp_lightning.data.bev)."""
        c = self.config
        channels = c.bev_shape_channels
        blocks = [(rng.normal(size=(n, channels)), rng.normal(size=(n, channels))) for n, rng in signatures]
        base = np.concatenate([b for b, _ in blocks])
        drift = np.concatenate([d for _, d in blocks])
        # Unit-variance channels: base and drift orthogonal, both of norm sqrt(C_s).
        base *= np.sqrt(channels) / np.linalg.norm(base, axis=1, keepdims=True)
        drift -= base * (drift * base).sum(1, keepdims=True) / channels
        drift *= np.sqrt(channels) / np.linalg.norm(drift, axis=1, keepdims=True)
        # C_s is the signatures' width; C_h is written only when not the default 32, so that a default world
        # file stays byte-identical to those written before the field existed (SyntheticBev reads 32 then).
        heat = {} if c.bev_heat_channels == 32 else {"heat_channels": np.int64(c.bev_heat_channels)}
        em = self.bev_emitters
        path.parent.mkdir(parents=True, exist_ok=True)
        write_npz(
            path,
            sample_token=np.array(self.bev_samples),
            sample_time=np.array(self.bev_times, dtype=np.float32),
            emitter_offsets=np.cumsum([0] + [len(e.instance) for e in em]).astype(np.int64),
            emitter_instance=np.concatenate([e.instance for e in em]).astype(np.int32),
            emitter_xy=np.concatenate([e.xy for e in em]).astype(np.float64),
            emitter_yaw=np.concatenate([e.yaw for e in em]).astype(np.float32),
            emitter_wl=np.concatenate([e.wl for e in em]).astype(np.float32),
            emitter_class=np.concatenate([e.cls for e in em]).astype(np.int8),
            emitter_amplitude=np.concatenate([e.amplitude for e in em]).astype(np.float32),
            signature_base=base.astype(np.float32),
            signature_drift=drift.astype(np.float32),
            seed=np.int64(c.seed), patch_size=np.int64(c.bev_patch_size), resolution=np.float64(c.bev_resolution),
            signature_drift_per_s=np.float64(c.signature_drift_per_s), signature_noise=np.float64(c.signature_noise),
            heat_noise=np.float64(c.heat_noise), background_noise=np.float64(c.bev_background_noise), **heat,
        )
