"""The BEV feature store: its patches equal the full maps' (MapBev) wherever it covers the query and are zero
where it keeps nothing; the writer takes numpy and torch maps of any dtype; the converter, data.bev=STORE,
the detection positions, and every error a user can meet."""

import copy
import importlib.util
import json
import math
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from nebp_lightning.data.bev import (BevStore, BevStoreError, BevStoreWriter, MapBev, convert_map_folder,
                                     coverage_mask, detection_positions, file_positions, write_map)
from nebp_lightning.data.bev.positions import detection_xy
from nebp_lightning.data.bev.store import CELLS, INDEX, META
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, detections_path, ensure_dataset
from nebp_lightning.errors import UserError
from nebp_lightning.lit.enhancer import make_bev_source

HEIGHT, WIDTH, RESOLUTION = 36, 44, 0.6
SHAPE_C, HEAT_C = 6, 3
MARGIN = 1.0
REACH = 3.5 / 2 + MARGIN  # (S - 1) / 2 * 0.5 m + margin, the default patch


def random_sample(rng, yaw: float, dtype=np.float16):
    """(feature map, heat map, origin, yaw, positions [5, 2]) of a random sample: float16-exact values, the
    positions inside the map's central part (global coordinates)."""
    shape = rng.normal(size=(SHAPE_C, HEIGHT, WIDTH)).astype(np.float16).astype(dtype)
    heat = rng.uniform(0, 1, size=(HEAT_C, HEIGHT, WIDTH)).astype(np.float16).astype(dtype)
    origin = rng.uniform(-500.0, 500.0, size=2)
    cells = rng.uniform([8, 8], [WIDTH - 8, HEIGHT - 8], size=(5, 2))  # (column, row)
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    positions = origin + RESOLUTION * (cells[:, :1] * u + cells[:, 1:] * v)
    return shape, heat, origin, yaw, positions


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Per-sample maps (a MapBev folder) and the store of the same maps around the samples' positions."""
    rng = np.random.default_rng(3)
    base = tmp_path_factory.mktemp("store")
    samples = {f"sample{k}": random_sample(rng, yaw) for k, yaw in enumerate([0.0, 0.4, -2.2, math.pi / 2])}
    for token, (shape, heat, origin, yaw, _) in samples.items():
        write_map(base / "maps" / f"{token}.npz", shape, heat, RESOLUTION, origin, yaw)
    positions = {token: sample[4] for token, sample in samples.items()}
    with BevStoreWriter(base / "store", positions=positions, margin=MARGIN) as writer:
        for token, (shape, heat, origin, yaw, _) in samples.items():
            writer.add(token, shape, heat, RESOLUTION, origin, yaw)
    return base, samples


def patches_close(a, b, atol=2e-5):
    for x, y in zip(a, b):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, rtol=0, atol=atol)


def test_store_patches_equal_full_map_patches_within_the_margin(world):
    base, samples = world
    store, maps = BevStore(base / "store"), MapBev(base / "maps")
    rng = np.random.default_rng(4)
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * MARGIN
    for token, (*_, positions) in samples.items():
        query = np.concatenate([positions + rng.uniform(-MARGIN, MARGIN, size=positions.shape),
                                positions[:1] + corners, positions])
        patches_close(store.patches(token, torch.from_numpy(query)), maps.patches(token, torch.from_numpy(query)))
        assert float(maps.patches(token, torch.from_numpy(query))[0].abs().min(0).values.max()) > 0.1


def test_store_reads_zeros_where_it_keeps_nothing(world):
    base, samples = world
    store, maps = BevStore(base / "store"), MapBev(base / "maps")
    for token, (*_, origin, yaw, positions) in samples.items():
        # every cell of the map farther than reach + 2 cells from every position, in x or in y, is not kept
        col, row = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
        u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        centres = origin + RESOLUTION * (col.reshape(-1, 1) * u + row.reshape(-1, 1) * v)
        far = (np.abs(centres[:, None] - positions[None]).max(-1) > REACH + 1.75 + 3 * RESOLUTION).all(1)
        query = torch.from_numpy(np.concatenate([centres[far][::7], [[1e12, -1e12]]]))  # and far off the map
        assert len(query) > 10
        shape, heat = store.patches(token, query)
        assert torch.equal(shape, torch.zeros_like(shape)) and torch.equal(heat, torch.zeros_like(heat))
        assert float(maps.patches(token, query)[0].abs().amax()) > 0.5  # the full map has values there


def test_whole_maps_without_positions_equal_the_full_maps_everywhere(world, tmp_path):
    base, samples = world
    with BevStoreWriter(tmp_path / "store") as writer:
        for token, (shape, heat, origin, yaw, _) in samples.items():
            writer.add(token, shape, heat, RESOLUTION, origin, yaw)
    store, maps = BevStore(tmp_path / "store"), MapBev(base / "maps")
    assert store.coverage == "full" and store.margin is None
    rng = np.random.default_rng(5)
    for token, (*_, origin, yaw, _) in samples.items():
        u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        cells = rng.uniform(-4, [WIDTH + 4, HEIGHT + 4], size=(40, 2))  # inside, across the edges and beyond
        query = torch.from_numpy(origin + RESOLUTION * (cells[:, :1] * u + cells[:, 1:] * v))
        patches_close(store.patches(token, query), maps.patches(token, query))


def test_float32_maps_are_stored_to_float16_rounding(tmp_path):
    rng = np.random.default_rng(6)
    shape, heat, origin, yaw, positions = random_sample(rng, 0.7)
    shape, heat = shape + rng.normal(0, 1e-3, shape.shape).astype(np.float32), heat.astype(np.float32)
    write_map(tmp_path / "maps" / "s.npz", shape, heat, RESOLUTION, origin, yaw)
    with BevStoreWriter(tmp_path / "store", {"s": positions}) as writer:
        writer.add("s", shape, heat, RESOLUTION, origin, yaw)
    query = torch.from_numpy(positions)
    store, full = BevStore(tmp_path / "store").patches("s", query), MapBev(tmp_path / "maps").patches("s", query)
    error = max(float((a - b).abs().amax()) for a, b in zip(store, full))
    assert 0 < error <= float(np.abs(shape).max()) * 2.0 ** -11 + 1e-5


def cells_read(positions, origin, yaw, reach):
    """[H, W] bool: the cells with a nonzero bilinear weight at some point of a dense grid over the squares of
    half side reach around the positions (brute force)."""
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    steps = np.linspace(-reach, reach, 161)
    grid = np.stack(np.meshgrid(steps, steps), -1).reshape(-1, 2)
    points = (positions[:, None] + grid[None]).reshape(-1, 2) - origin
    col, row = points @ u / RESOLUTION, points @ v / RESOLUTION
    out = np.zeros((HEIGHT, WIDTH), dtype=bool)
    for di in (0, 1):
        for dj in (0, 1):
            i, j = np.floor(row).astype(int) + di, np.floor(col).astype(int) + dj
            weight = (1 - np.abs(row - i)) * (1 - np.abs(col - j))
            ok = (weight > 0) & (i >= 0) & (i < HEIGHT) & (j >= 0) & (j < WIDTH)
            out[i[ok], j[ok]] = True
    return out


def test_coverage_mask_is_the_set_of_cells_a_read_within_reach_can_use():
    """Against brute force: the bilinear neighbours with a nonzero weight of a dense grid of points in the
    square of half side reach are kept, and nothing is kept beyond those of a slightly larger square."""
    rng = np.random.default_rng(7)
    for yaw in (0.0, 0.3, 2.5):
        origin = rng.uniform(-50, 50, 2)
        u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        cells = rng.uniform([2, 2], [WIDTH - 2, HEIGHT - 2], size=(3, 2))
        positions = origin + RESOLUTION * (cells[:, :1] * u + cells[:, 1:] * v)
        mask = coverage_mask(HEIGHT, WIDTH, RESOLUTION, origin, yaw, positions, REACH)

        assert not (cells_read(positions, origin, yaw, REACH) & ~mask).any()
        assert not (mask & ~cells_read(positions, origin, yaw, REACH + 0.1 * RESOLUTION)).any()
        assert 0 < mask.sum() < mask.size
    assert not coverage_mask(HEIGHT, WIDTH, RESOLUTION, np.zeros(2), 0.0, np.zeros((0, 2)), REACH).any()


CONVERSIONS = {"numpy float32": lambda a: a.astype(np.float32), "numpy float64": lambda a: a.astype(np.float64),
               "torch float16": torch.from_numpy, "torch bfloat16": lambda a: torch.from_numpy(a).to(torch.bfloat16)}


@pytest.mark.parametrize("dtype", list(CONVERSIONS))
def test_writer_takes_numpy_and_torch_maps_of_any_dtype(world, tmp_path, dtype):
    base, samples = world
    token = "sample1"
    shape, heat, origin, yaw, positions = samples[token]
    maps = MapBev(base / "maps")
    if dtype == "torch bfloat16":  # bfloat16 holds fewer digits: compare with the full maps of its values
        shape, heat = (torch.from_numpy(a).to(torch.bfloat16).float().numpy().astype(np.float16) for a in (shape, heat))
        write_map(tmp_path / "maps" / f"{token}.npz", shape, heat, RESOLUTION, origin, yaw)
        maps = MapBev(tmp_path / "maps")
    convert = CONVERSIONS[dtype]
    with BevStoreWriter(tmp_path / "store", {token: positions}) as writer:
        writer.add(token, convert(shape), convert(heat), np.float32(RESOLUTION), torch.tensor(origin), float(yaw))
    query = torch.from_numpy(positions + 0.3)
    patches_close(BevStore(tmp_path / "store").patches(token, query), maps.patches(token, query))


def test_store_declares_widths_layout_and_patch_geometry(tmp_path):
    rng = np.random.default_rng(8)
    shape, heat, origin, yaw, positions = random_sample(rng, 0.0)
    layout = ("car", "pedestrian", "objectness")
    with BevStoreWriter(tmp_path / "store", {"s": positions}, margin=0.5, patch_size=5, patch_resolution=0.4,
                        heat_layout=layout) as writer:
        writer.add("s", shape, heat, RESOLUTION, origin, yaw)
    store = BevStore(tmp_path / "store")
    assert (store.shape_channels, store.heat_channels, store.heat_layout) == (SHAPE_C, HEAT_C, layout)
    assert (store.patch_size, store.resolution, store.margin, len(store)) == (5, 0.4, 0.5, 1)
    assert "s" in store and store.sample_tokens() == ["s"]
    shape_patch, heat_patch = store.patches("s", torch.from_numpy(positions))
    assert shape_patch.shape == (5, SHAPE_C, 5, 5) and heat_patch.shape == (5, HEAT_C, 5, 5)
    assert store.patches("s", torch.zeros(0, 2))[0].shape == (0, SHAPE_C, 5, 5)


def test_a_pickled_store_opens_its_file_again_instead_of_copying_it(world):
    base, samples = world
    store = BevStore(base / "store")
    query = torch.from_numpy(samples["sample0"][4])
    before = store.patches("sample0", query)
    data = pickle.dumps(store)
    assert len(data) < (base / "store" / CELLS).stat().st_size / 4
    patches_close(pickle.loads(data).patches("sample0", query), before, atol=0)
    patches_close(copy.deepcopy(store).patches("sample0", query), before, atol=0)


def load_script():
    path = Path(__file__).resolve().parents[1] / "scripts" / "convert_bev.py"
    spec = importlib.util.spec_from_file_location("convert_bev", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_converter_writes_the_folder_s_maps_and_layout(world, tmp_path, capsys):
    base, samples = world
    layout = ("car", "truck", "objectness")
    shape, heat, origin, yaw, positions = samples["sample2"]
    write_map(tmp_path / "maps" / "a.npz", shape, heat, RESOLUTION, origin, yaw, heat_layout=layout)
    write_map(tmp_path / "maps" / "b.npz", shape[:, ::-1], heat, RESOLUTION, origin + 1.0, yaw, heat_layout=layout)
    convert_map_folder(tmp_path / "maps", tmp_path / "whole", progress=False)
    store, maps = BevStore(tmp_path / "whole"), MapBev(tmp_path / "maps")
    assert store.sample_tokens() == ["a", "b"] and store.heat_layout == layout and store.coverage == "full"
    for token in ("a", "b"):
        query = torch.from_numpy(positions + 2.0)
        patches_close(store.patches(token, query), maps.patches(token, query))

    # the script, with positions from a detection file (every box of the file)
    box = {"size": [2, 4, 1.5], "rotation": [1, 0, 0, 0], "velocity": [0, 0], "detection_name": "car",
           "detection_score": 0.9, "attribute_name": ""}
    results = {"a": [dict(box, sample_token="a", translation=[*positions[0], 0.0])], "b": []}
    (tmp_path / "det.json").write_text(json.dumps({"meta": {}, "results": results}))
    script = load_script()
    assert script.main(["--maps", str(tmp_path / "maps"), "--store", str(tmp_path / "kept"), "--detections",
                        str(tmp_path / "det.json"), "--margin", "0.5"]) == 0
    kept = BevStore(tmp_path / "kept")
    assert kept.sample_tokens() == ["a", "b"] and kept.margin == 0.5
    query = torch.from_numpy(positions[:1] + [[0.5, -0.5]])
    patches_close(kept.patches("a", query), maps.patches("a", query))
    assert float(kept.patches("b", query)[0].abs().amax()) == 0.0  # no detection in b: nothing kept
    assert "BEV store:" in capsys.readouterr().out

    # bad input: exit code 2, one line, nothing written
    assert script.main(["--maps", str(tmp_path / "nothing"), "--store", str(tmp_path / "bad")]) == 2
    assert script.main(["--maps", str(tmp_path / "maps"), "--store", str(tmp_path / "bad"), "--margin", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "margin" in err[1] and not (tmp_path / "bad").exists()


def test_data_bev_reads_a_store_or_a_per_sample_folder(world):
    base, _ = world
    store = make_bev_source(str(base / "store"), None)
    assert isinstance(store, BevStore) and (store.shape_channels, store.heat_channels) == (SHAPE_C, HEAT_C)
    assert type(make_bev_source(str(base / "maps"), None)) is MapBev


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    config = SyntheticConfig(num_train_scenes=0, num_val_scenes=1, num_test_scenes=0, scene_seconds=3.0)
    root = ensure_dataset(config, tmp_path_factory.mktemp("data"))
    return NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT), progress=False)


def test_detection_positions_are_the_tracker_s_detections_and_the_next_sample_s_moved_back(source):
    positions = detection_positions(source, progress=False)
    frames = source.frames(source.scene_tokens[0])
    assert list(positions) == [f.sample_token for f in frames]
    for k, frame in enumerate(frames):
        own = np.concatenate([frame.detections[name].z[:, :2].numpy() for name in TRACKING_CLASSES])
        if k + 1 < len(frames):
            later = frames[k + 1]
            dt = later.timestamp - frame.timestamp
            moved = np.concatenate([(later.detections[n].z[:, :2] - dt * later.detections[n].z[:, 2:]).numpy()
                                    for n in TRACKING_CLASSES])
            own = np.concatenate([own, moved])
        np.testing.assert_allclose(positions[frame.sample_token], own)
    alone = detection_positions(source, next_sample=False, progress=False)
    assert len(alone[frames[0].sample_token]) == sum(len(d) for d in frames[0].detections.values()) > 0

    raw = json.loads(source.detections_path.read_text())["results"]
    from_file = file_positions(source.detections_path, progress=False)
    token = frames[0].sample_token
    expected = sorted((b["translation"][0], b["translation"][1]) for b in raw[token]
                      if b["detection_name"] in TRACKING_CLASSES)
    np.testing.assert_allclose(sorted(map(tuple, from_file[token])), expected)
    assert detection_xy({}).shape == (0, 2)


def test_query_coverage_script_prints_shares_that_grow_with_the_margin(capsys):
    path = Path(__file__).resolve().parents[1] / "scripts" / "bev_query_coverage.py"
    spec = importlib.util.spec_from_file_location("bev_query_coverage", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main(["--scenes", "1", "--scene-seconds", "4"]) == 0
    out = capsys.readouterr().out
    lines = out[out.index("PO queries"):].strip().splitlines()
    assert int(lines[0].split(":")[1].split(",")[0]) > 0
    table = np.array([[float(x) for x in line.split()] for line in lines[2:]])
    np.testing.assert_array_equal(table[:, 0], script.MARGINS)
    assert (np.diff(table[:, 1:], axis=0) >= 0).all() and (table[:, 1:] <= 1).all()
    assert (table[:, 1] >= table[:, 2]).all() and table[-1, 3] > 0.5  # the next sample's detections add coverage


# --- errors: one line naming the store, the sample and the field; UserErrors (the CLI's exit code 2) ---------


def sample_maps(rng=None):
    rng = rng or np.random.default_rng(9)
    shape, heat, origin, yaw, positions = random_sample(rng, 0.2)
    return shape, heat, origin, yaw, positions


def expect(error, *parts):
    text = str(error.value)
    assert isinstance(error.value, UserError) and "\n" not in text
    for part in parts:
        assert part in text, text


@pytest.mark.parametrize("change, field, words", [
    (lambda s, h, o, y: (s[:2], h, o, y), "feature_map", "has 2 channels, the store's earlier samples have 6"),
    (lambda s, h, o, y: (s, h[:1], o, y), "heat_map", "has 1 channels"),
    (lambda s, h, o, y: (np.where(np.arange(WIDTH) == 3, np.nan, s), h, o, y), "feature_map", "NaN or infinite"),
    (lambda s, h, o, y: (s, np.where(np.arange(WIDTH) == 3, np.inf, h), o, y), "heat_map", "NaN or infinite"),
    (lambda s, h, o, y: (s.astype(np.float32) * 1e5, h, o, y), "feature_map", "float16 range"),
    (lambda s, h, o, y: (s[0], h, o, y), "feature_map", "[C, H, W]"),
    (lambda s, h, o, y: (s[:, :0], h[:, :0], o, y), "feature_map", "[C, H, W]"),
    (lambda s, h, o, y: (s, h[:, 1:], o, y), "heat_map", "differ"),
    (lambda s, h, o, y: (s, h, o[:1], y), "origin", "2 finite numbers"),
    (lambda s, h, o, y: (s, h, o, float("nan")), "yaw", "finite"),
    (lambda s, h, o, y: (s.astype(str), h, o, y), "feature_map", "real numbers"),
])
def test_writer_refuses_a_map_it_cannot_store(tmp_path, change, field, words):
    shape, heat, origin, yaw, positions = sample_maps()
    path = tmp_path / "store"
    with pytest.raises(BevStoreError) as error, BevStoreWriter(path, {"a": positions, "b": positions}) as writer:
        writer.add("a", shape, heat, RESOLUTION, origin, yaw)
        changed_shape, changed_heat, changed_origin, changed_yaw = change(shape, heat, origin, yaw)
        writer.add("b", changed_shape, changed_heat, RESOLUTION, changed_origin, changed_yaw)
    expect(error, str(path), "'b'", field, words)
    assert not path.exists() and os.listdir(tmp_path) == []  # a failed run leaves nothing, not even its temporary


def test_writer_refuses_a_bad_resolution_a_duplicate_a_missing_position_and_a_wrong_layout(tmp_path):
    shape, heat, origin, yaw, positions = sample_maps()
    path = tmp_path / "store"
    writer = BevStoreWriter(path, {"a": positions})
    for resolution in (0.0, -1.0, float("inf")):
        with pytest.raises(BevStoreError) as error:
            writer.add("a", shape, heat, resolution, origin, yaw)
        expect(error, str(path), "'a'", "resolution")
    writer.add("a", shape, heat, RESOLUTION, origin, yaw)
    with pytest.raises(BevStoreError) as error:
        writer.add("a", shape, heat, RESOLUTION, origin, yaw)
    expect(error, str(path), "'a'", "sample_token", "added twice")
    with pytest.raises(BevStoreError) as error:
        writer.add("c", shape, heat, RESOLUTION, origin, yaw)
    expect(error, str(path), "'c'", "positions", "no entry")
    writer.close()
    assert BevStore(path).sample_tokens() == ["a"]

    with pytest.raises(BevStoreError) as error:
        BevStoreWriter(path)
    expect(error, str(path), "already exists")
    with pytest.raises(BevStoreError) as error, BevStoreWriter(tmp_path / "other", heat_layout=["car"]) as writer:
        writer.add("a", shape, heat, RESOLUTION, origin, yaw)
    expect(error, "'a'", "heat_map", "has 3 channels, heat_layout names 1")
    for options, field in (({"margin": -0.5}, "margin"), ({"margin": "1"}, "margin"), ({"patch_size": 0}, "patch_size"),
                           ({"patch_size": 2.5}, "patch_size"), ({"patch_resolution": 0.0}, "patch_resolution")):
        with pytest.raises(BevStoreError) as error:
            BevStoreWriter(tmp_path / "other", **options)
        expect(error, field)
    with pytest.raises(BevStoreError) as error, BevStoreWriter(tmp_path / "empty"):
        pass
    expect(error, "none was added")
    assert sorted(os.listdir(tmp_path)) == ["store"]


@pytest.fixture
def small_store(tmp_path):
    shape, heat, origin, yaw, positions = sample_maps()
    with BevStoreWriter(tmp_path / "store", {"a": positions, "b": positions}) as writer:
        writer.add("a", shape, heat, RESOLUTION, origin, yaw)
        writer.add("b", shape[:, ::-1], heat[:, :, ::-1], RESOLUTION, origin, yaw)
    return tmp_path / "store", positions


def test_reading_a_missing_sample_names_the_store_and_the_token(small_store):
    path, positions = small_store
    with pytest.raises(BevStoreError) as error:
        BevStore(path).patches("nope", torch.from_numpy(positions))
    expect(error, str(path), "'nope'", "sample_token", "not in the store")


def test_a_corrupt_chunk_is_caught_when_its_sample_is_read(small_store):
    path, positions = small_store
    intact = BevStore(path).patches("a", torch.from_numpy(positions))
    cells = bytearray((path / CELLS).read_bytes())
    cells[len(cells) - 700] ^= 0x10  # a bit of sample b's cells
    (path / CELLS).write_bytes(bytes(cells))
    store = BevStore(path)
    patches_close(store.patches("a", torch.from_numpy(positions)), intact, atol=0)
    with pytest.raises(BevStoreError) as error:
        store.patches("b", torch.from_numpy(positions))
    expect(error, str(path), "'b'", CELLS, "crc32", "corrupt")


def test_a_truncated_cells_file_is_caught_when_the_store_opens(small_store):
    path, _ = small_store
    size = (path / CELLS).stat().st_size
    with open(path / CELLS, "r+b") as file:
        file.truncate(size - 100)
    with pytest.raises(BevStoreError) as error:
        BevStore(path)
    expect(error, str(path), "'b'", CELLS, "truncated")


@pytest.mark.parametrize("edit, field", [
    (lambda text: text[:-5], "not valid JSON"),
    (lambda text: "[]", "expected an object"),
    (lambda text: text.replace('"nebp-bev-store"', '"zarr"'), "format"),
    (lambda text: text.replace('"version": 1', '"version": 7'), "version"),
    (lambda text: text.replace('"shape_channels": 6', '"shape_channels": "6"'), "shape_channels"),
    (lambda text: text.replace('"heat_layout": null', '"heat_layout": ["car"]'), "heat_layout"),
    (lambda text: text.replace('"dtype": "float16"', '"dtype": "float32"'), "dtype"),
    (lambda text: text.replace('"patch_size": 8,', ''), "patch_size"),
    (lambda text: text.replace('"samples": 2', '"samples": 3'), "samples"),
])
def test_a_malformed_meta_json_names_the_store_and_the_field(small_store, edit, field):
    path, _ = small_store
    (path / META).write_text(edit((path / META).read_text()))
    with pytest.raises(BevStoreError) as error:
        BevStore(path)
    expect(error, str(path), field)


def test_a_missing_index_or_cells_file_names_it(small_store):
    path, _ = small_store
    (path / CELLS).unlink()
    with pytest.raises(BevStoreError) as error:
        BevStore(path)
    expect(error, str(path), CELLS, "missing")
    (path / INDEX).unlink()
    with pytest.raises(BevStoreError) as error:
        BevStore(path)
    expect(error, str(path), INDEX, "missing")


@pytest.mark.parametrize("encoder_side", [8, 5])
def test_an_encoder_reading_other_patches_than_the_store_cuts_is_refused_naming_both(tmp_path, encoder_side):
    from functools import partial

    from nebp_lightning.errors import ConfigError
    from nebp_lightning.lit.enhancer import check_patch_size
    from nebp_lightning.nn.encoder import BevEncoder, BevInputs
    from nebp_lightning.nn.nebp_plus import NebpPlusNetworks

    rng = np.random.default_rng(0)
    shape, heat, origin, yaw, positions = random_sample(rng, 0.3)
    path = tmp_path / "store"
    with BevStoreWriter(path, {"s": positions}, patch_size=5) as writer:
        writer.add("s", shape, heat, RESOLUTION, origin, yaw)
    store = BevStore(path)
    networks = NebpPlusNetworks(encoder=partial(BevEncoder, patch_size=encoder_side),
                                bev=BevInputs(True, SHAPE_C, HEAT_C, None))
    if encoder_side == store.patch_size:
        check_patch_size(networks, store, str(path))  # the store's patches feed this encoder
        feature, heat = store.patches("s", torch.as_tensor(positions[:2], dtype=torch.float32))
        assert networks.encoder.shape(feature).shape == (2, 64) and networks.encoder.heat(heat).shape == (2, 32)
        return
    with pytest.raises(ConfigError, match=rf"^data\.bev={path}: its patches are 5 x 5 cells, the BEV encoder reads "
                                          rf"8 x 8 \(model\.networks\.encoder\.patch_size\): set "
                                          rf"model\.networks\.encoder\.patch_size=5"):
        check_patch_size(networks, store, str(path))
