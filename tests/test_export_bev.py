"""scripts/export_bev.py and data/bev/export.py: a backbone's maps of generated LiDAR sweeps into a BEV store
whose patches are the backbone's full maps sampled where the networks look; data.bev=STORE trains; errors."""

import dataclasses
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from pyquaternion import Quaternion

from nebp_lightning.cli import CONFIG_DIR, build_training, run_train, to_plain
from nebp_lightning.data.bev.export import load_sweep
from nebp_lightning.data.bev.standin import StandInBackbone
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.nuscenes import load_tables
from nebp_lightning.data.resolve import resolve_data

ROOT = Path(__file__).resolve().parents[1]
WORLD = [
    "data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1", "data.synthetic.num_test_scenes=1",
    "data.synthetic.scene_seconds=6", "data.synthetic.objects_per_scene=12", "data.synthetic.write_sweeps=true",
    "data.window_length=4", "trainer.max_epochs=1", "progress=false", "trainer.enable_progress_bar=false",
]
SPLITS = ("synth_train", "synth_val", "synth_test")


def _load_script():
    spec = importlib.util.spec_from_file_location("export_bev", ROOT / "scripts" / "export_bev.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


export_bev = _load_script()


def compose_train(overrides, out_dir):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=[*WORLD, f"paths.output_dir={out_dir}", f"paths.root_dir={ROOT}",
                                           *overrides])


@pytest.fixture(scope="module")
def world(data_cache, tmp_path_factory):
    """The generated data root with its sweeps (the config train.py composes, so training finds it)."""
    return resolve_data(to_plain(compose_train([], tmp_path_factory.mktemp("cfg")).data))


def export_args(world, store, *extra, backbone="nebp_lightning.data.bev.standin:stand_in"):
    root = world.dataroot
    return ["--dataroot", str(root), "--version", world.version, "--split", *SPLITS,
            "--detections", *(str(root / "detections" / f"{s.split('_')[1]}.json") for s in SPLITS),
            "--backbone", backbone, "--store", str(store), "--no-progress", *extra]


# A CenterPoint-like width: C_s feature channels, one heat channel per nuScenes detection class (task order).
DETECTION_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
                     "pedestrian", "traffic_cone")


def wide_backbone():
    return StandInBackbone(shape_channels=96, heat_channels=len(DETECTION_CLASSES), resolution=1.0, hidden=8, seed=3)


@pytest.fixture(scope="module")
def store(world, tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "standin.store"
    layout = ",".join(DETECTION_CLASSES)
    assert export_bev.main(export_args(world, path, "--heat-layout", layout,
                                       backbone="test_export_bev:wide_backbone")) == 0
    return path


def bilinear(maps: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """maps [C, H, W] read at fractional (col, row) [P] with zeros beyond the edge: [P, C]."""
    _, height, width = maps.shape
    j0, i0 = np.floor(col).astype(int), np.floor(row).astype(int)
    out = np.zeros((len(col), maps.shape[0]))
    for di, dj in ((0, 0), (0, 1), (1, 0), (1, 1)):
        i, j = i0 + di, j0 + dj
        weight = (1 - np.abs(row - i)) * (1 - np.abs(col - j))
        inside = (i >= 0) & (i < height) & (j >= 0) & (j < width)
        out[inside] += weight[inside, None] * maps[:, i[inside], j[inside]].T
    return out


def direct_patches(module, nusc, dataroot, token, xy, size, resolution):
    """The stand-in's full sensor-frame maps of a sample, read at the patch cells around xy [N, 2] (global)
    through the devkit's calibrated_sensor and ego_pose: [N, C_s + C_h, S, S]."""
    sample = nusc.get("sample", token)
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs, pose = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
    rotation = Quaternion(pose["rotation"]).rotation_matrix @ Quaternion(cs["rotation"]).rotation_matrix
    translation = Quaternion(pose["rotation"]).rotate(cs["translation"]) + np.array(pose["translation"])
    points = np.fromfile(dataroot / sd["filename"], dtype=np.float32).reshape(-1, 5)
    with torch.no_grad():
        feature, heat = module(torch.from_numpy(points))
    maps = torch.cat([feature, heat]).numpy().astype(np.float64)
    offset = (np.arange(size) - (size - 1) / 2) * resolution
    rows, cols = np.meshgrid(offset, offset, indexing="ij")
    query = xy[:, None, None, :] + np.stack([cols, rows], axis=-1)[None]  # columns along global x
    sensor = (query.reshape(-1, 2) - translation[:2]) @ rotation[:2, :2]  # R^T (p - t) in the plane
    col = (sensor[:, 0] - module.origin[0]) / module.resolution
    row = (sensor[:, 1] - module.origin[1]) / module.resolution
    values = bilinear(maps, col, row)
    return values.reshape(len(xy), size, size, -1).transpose(0, 3, 1, 2)


def detections_xy(world, nusc, token, within=50.0):
    """Tracking-class detections of a sample within `within` m of the ego (inside the loader's ROI)."""
    results = {}
    for split in SPLITS:
        path = world.dataroot / "detections" / f"{split.split('_')[1]}.json"
        results.update(json.loads(path.read_text())["results"])
    sd = nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])
    ego = np.array(nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2])
    xy = np.array([b["translation"][:2] for b in results[token] if b["detection_name"] in TRACKING_CLASSES])
    return xy[np.all(np.abs(xy - ego) <= within, axis=1)]


def test_the_store_holds_the_backbones_maps_sampled_at_the_detections(world, store):
    from nebp_lightning.data.bev.store import BevStore

    nusc = load_tables(world.dataroot, world.version)
    bev = BevStore(store)
    module = wide_backbone()
    tokens = {s["token"] for s in nusc.sample}
    assert set(bev.sample_tokens()) == tokens
    assert (bev.shape_channels, bev.heat_channels, bev.heat_layout) == (96, 10, DETECTION_CLASSES)
    checked = 0
    for sample in nusc.sample[::7]:
        xy = detections_xy(world, nusc, sample["token"])
        # at the detections and at points within the store's margin (1 m) of them, in global x and y
        for query in (xy, xy + np.array([0.9, -0.9])):
            shape, heat = bev.patches(sample["token"], torch.from_numpy(query))
            direct = direct_patches(module, nusc, world.dataroot, sample["token"], query, bev.patch_size,
                                    bev.resolution)
            read = torch.cat([shape, heat], dim=1).numpy()
            scale = np.abs(direct).max()
            assert scale > 0.1 and np.abs(direct[:, :96]).std() > 0.01  # the maps vary: not a vacuous check
            np.testing.assert_allclose(read, direct, rtol=2e-3, atol=2e-3 * scale)  # float16 storage
            checked += len(query)
    assert checked > 50


def test_training_reads_the_exported_store(world, store, tmp_path):
    cfg = compose_train(["experiment=nebp_plus", "debug=fdr", f"data.bev={store}"], tmp_path)
    model = build_training(cfg, tmp_path / "built")[1]
    assert (model.hparams.shape_channels, model.hparams.heat_channels) == (96, 10)  # the encoder reads the store
    assert tuple(model.hparams.heat_layout) == DETECTION_CLASSES
    metrics = run_train(cfg, tmp_path)
    assert 0.0 <= metrics["amota"] <= 1.0


def test_several_sweeps_are_moved_into_the_key_frame_with_their_time_lag(world):
    nusc = load_tables(world.dataroot, world.version)
    scene = nusc.scene[0]
    first = nusc.get("sample", scene["first_sample_token"])
    token = first["next"]  # the second key frame: one earlier sweep in the synthetic log (key frames only)
    one, two = load_sweep(nusc, world.dataroot, first["token"]), load_sweep(nusc, world.dataroot, token, sweeps=3)
    own = load_sweep(nusc, world.dataroot, token)
    assert len(two) == len(own) + len(one)
    np.testing.assert_array_equal(two[:len(own), :4], own[:, :4])
    assert np.all(two[:len(own), 4] == 0) and np.allclose(two[len(own):, 4], 0.5)
    # the earlier sweep's points, moved into this key frame's sensor frame, land where they were in global
    def to_global(points, sample_token):
        sd = nusc.get("sample_data", nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        ego = points @ Quaternion(cs["rotation"]).rotation_matrix.T + cs["translation"]
        return ego @ Quaternion(pose["rotation"]).rotation_matrix.T + pose["translation"]
    np.testing.assert_allclose(to_global(two[len(own):, :3].astype(np.float64), token),
                               to_global(one[:, :3].astype(np.float64), first["token"]), atol=1e-3)


class BatchedBackbone(StandInBackbone):
    """Returns its maps with a batch dimension: the mistake the export must name."""

    def forward(self, points):
        feature, heat = super().forward(points)
        return feature[None], heat[None]


def batched_backbone():
    return BatchedBackbone(resolution=2.0)


def no_geometry():
    return torch.nn.Conv2d(1, 1, 1)


def error_line(capsys) -> str:
    """The one `Error: ...` line of a failed run's stderr (the stages before it print their own lines)."""
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("Error")]
    assert len(lines) == 1, lines
    return lines[0]


def test_errors_are_one_line_naming_the_sample_and_the_file_and_nothing_is_written(world, tmp_path, capsys):
    nusc = load_tables(world.dataroot, world.version)
    first = nusc.sample[0]["token"]
    out = tmp_path / "bad.store"

    assert export_bev.main(export_args(world, out, backbone="test_export_bev:batched_backbone")) == 2
    error = error_line(capsys)
    assert first in error and "feature_map" in error and "[1, 64, 54, 54]" in error
    assert not out.exists() and not list(tmp_path.iterdir())

    assert export_bev.main(export_args(world, out, "--heat-layout", "car,truck",
                                       backbone="test_export_bev:wide_backbone")) == 2
    error = error_line(capsys)
    assert first in error and "heat_map" in error and "10 channels" in error and not out.exists()

    assert export_bev.main(export_args(world, out, backbone="test_export_bev:no_geometry")) == 2
    error = error_line(capsys)
    assert "declares no map resolution and no origin" in error and "--resolution" in error and not out.exists()

    assert export_bev.main(export_args(world, out, "--device", "cuda:7")) == 2
    assert "--device=cuda:7" in error_line(capsys) and not out.exists()

    # a data root whose sweep of one sample is missing
    copy = tmp_path / "root"
    shutil.copytree(world.dataroot, copy)
    sd = nusc.get("sample_data", nusc.sample[5]["data"]["LIDAR_TOP"])
    (copy / sd["filename"]).unlink()
    assert export_bev.main(export_args(dataclasses.replace(world, dataroot=copy), out)) == 2
    error = error_line(capsys)
    assert nusc.sample[5]["token"] in error and str(copy / sd["filename"]) in error
    assert not out.exists()


def test_the_backbone_factory_and_its_checkpoint(tmp_path):
    from nebp_lightning.data.bev.export import load_backbone
    from nebp_lightning.errors import ConfigError, MissingFileError

    trained = StandInBackbone(shape_channels=96, heat_channels=len(DETECTION_CLASSES), resolution=1.0, hidden=8,
                              seed=11)
    path = tmp_path / "backbone.pth"
    torch.save({"state_dict": trained.state_dict()}, path)
    module = load_backbone("test_export_bev:wide_backbone", path)
    assert not module.training
    for name, value in trained.state_dict().items():
        assert torch.equal(module.state_dict()[name], value)
    assert not torch.equal(wide_backbone().head.weight, trained.head.weight)  # the file's weights, not the seed's
    torch.save(StandInBackbone(shape_channels=8).state_dict(), path)
    with pytest.raises(ConfigError, match=f"{path} does not fit test_export_bev:wide_backbone"):
        load_backbone("test_export_bev:wide_backbone", path)
    path.write_text("not a checkpoint")
    with pytest.raises(ConfigError, match=f"{path} cannot be read as a state dict"):
        load_backbone("test_export_bev:wide_backbone", path)
    with pytest.raises(MissingFileError, match="missing.pth does not exist"):
        load_backbone("test_export_bev:wide_backbone", tmp_path / "missing.pth")
    for spec, message in (("nomodule", "expected pkg.module:factory"), ("no_such_package:f", "cannot import it"),
                          ("test_export_bev:DETECTION_CLASSES", "is a tuple, not a function"),
                          ("builtins:dict", "returned a dict, not a torch.nn.Module")):
        with pytest.raises(ConfigError, match=message):
            load_backbone(spec)
