"""BEV patches: synthetic appearance that identifies instances over time; exported maps round-trip."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nebp_lightning.data.bev import (DEFAULT_HEAT_LAYOUT, BevMapError, MapBev, NoBev, SyntheticBev, class_aligned_heat,
                                     synthetic_heat_layout, write_map)
from nebp_lightning.data.classes import TRACKING_CLASSES, tracking_class_of_category
from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, detections_path, generate
from nebp_lightning.errors import ConfigError

CONFIG = SyntheticConfig(seed=11, num_train_scenes=1, num_val_scenes=1, num_test_scenes=0, scene_seconds=5.0)


@pytest.fixture(scope="session")
def root(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("bev") / "root", CONFIG)


@pytest.fixture(scope="session")
def bev(root) -> SyntheticBev:
    return SyntheticBev(root)


@pytest.fixture(scope="session")
def tables(root):
    version = root / CONFIG.version
    anns = json.loads((version / "sample_annotation.json").read_text())
    categories = {c["token"]: c["name"] for c in json.loads((version / "category.json").read_text())}
    instance_class = {i["token"]: tracking_class_of_category(categories[i["category_token"]])
                      for i in json.loads((version / "instance.json").read_text())}
    return {a["token"]: a for a in anns}, instance_class


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0))


def true_detections(root, tables):
    """(detection, annotation) pairs of the val split: same class, the nearest visible annotation within 1 m."""
    anns, instance_class = tables
    by_sample: dict[str, list[dict]] = {}
    for a in anns.values():
        by_sample.setdefault(a["sample_token"], []).append(a)
    pairs, false_alarms = [], []
    for token, boxes in json.loads(detections_path(root, VAL_SPLIT).read_text())["results"].items():
        for b in boxes:
            if b["detection_name"] not in TRACKING_CLASSES:
                continue
            candidates = [a for a in by_sample.get(token, []) if instance_class[a["instance_token"]] == b["detection_name"]]
            dist = [np.linalg.norm(np.subtract(a["translation"][:2], b["translation"][:2])) for a in candidates]
            if dist and min(dist) < 1.0 and candidates[int(np.argmin(dist))]["num_lidar_pts"] > 0:
                pairs.append((b, candidates[int(np.argmin(dist))]))
            elif not dist or min(dist) > 5.0:
                false_alarms.append(b)
    return pairs, false_alarms, by_sample


def test_detection_patch_resembles_the_same_instance_in_the_previous_frame(root, bev, tables):
    anns, instance_class = tables
    pairs, _, by_sample = true_detections(root, tables)
    same, other = [], []
    for det, ann in pairs:
        if not ann["prev"]:
            continue
        prev = anns[ann["prev"]]
        rivals = [a for a in by_sample[prev["sample_token"]] if a["instance_token"] != ann["instance_token"]
                  and instance_class[a["instance_token"]] == instance_class[ann["instance_token"]]
                  and a["num_lidar_pts"] > 0]
        if not rivals:
            continue
        now, _ = bev.patches(det["sample_token"], torch.tensor([det["translation"][:2]]))
        before, _ = bev.patches(prev["sample_token"],
                                torch.tensor([prev["translation"][:2], rivals[0]["translation"][:2]]))
        same.append(cosine(now[0], before[0]))
        other.append(cosine(now[0], before[1]))
    same, other = np.array(same), np.array(other)
    assert len(same) > 50
    assert (same > other).mean() > 0.9
    assert same.mean() - other.mean() > 0.2


def test_false_alarms_carry_weak_signatures_and_heat_carries_the_class(root, bev, tables):
    pairs, false_alarms, _ = true_detections(root, tables)
    assert len(false_alarms) > 20

    def centre_norms(boxes):
        out = []
        for b in boxes:
            shape, _ = bev.patches(b["sample_token"], torch.tensor([b["translation"][:2]]))
            out.append(float(shape[0, :, 3:5, 3:5].norm()))
        return np.array(out)

    assert np.median(centre_norms([d for d, _ in pairs])) > 1.5 * np.median(centre_norms(false_alarms))
    hits = []
    for det, _ in pairs:
        _, heat = bev.patches(det["sample_token"], torch.tensor([det["translation"][:2]]))
        groups = heat[0, :28, 3:5, 3:5].mean(dim=(1, 2)).reshape(7, 4).mean(dim=1)
        hits.append(TRACKING_CLASSES[int(groups.argmax())] == det["detection_name"])
    assert np.mean(hits) > 0.8


def test_class_aligned_heat_puts_the_claimed_class_group_first(root, bev, tables):
    """Row n's own class group moves to channels 0..3, the other classes keep their order, objectness stays
    last; on the synthetic world the aligned group 0 then carries a true detection's class evidence."""
    heat = torch.arange(32.0).repeat(3, 1)[:, :, None, None].expand(3, 32, 2, 2).clone()
    aligned = class_aligned_heat(heat, torch.tensor([0, 3, 6]))
    expected = [list(range(32)),
                [12, 13, 14, 15, *range(0, 12), *range(16, 28), 28, 29, 30, 31],
                [24, 25, 26, 27, *range(0, 24), 28, 29, 30, 31]]
    assert aligned[:, :, 1, 0].tolist() == expected
    assert class_aligned_heat(heat[:0], torch.zeros(0, dtype=torch.long)).shape == (0, 32, 2, 2)
    with pytest.raises(ValueError, match="class indices must lie in"):
        class_aligned_heat(heat, torch.tensor([0, 7, 1]))
    with pytest.raises(ValueError, match="one class index per patch"):
        class_aligned_heat(heat, torch.tensor([0, 1]))
    pairs, _, _ = true_detections(root, tables)
    own = []
    for det, _ in pairs[:40]:
        _, patch = bev.patches(det["sample_token"], torch.tensor([det["translation"][:2]]))
        c = torch.tensor([TRACKING_CLASSES.index(det["detection_name"])])
        groups = class_aligned_heat(patch, c)[0, :28, 3:5, 3:5].mean(dim=(1, 2)).reshape(7, 4).mean(dim=1)
        own.append(int(groups.argmax()) == 0)
    assert np.mean(own) > 0.8


def test_synthetic_patches_are_a_function_of_position(bev):
    token = next(iter(bev.index))
    xy = torch.tensor([[10.0, -3.0], [10.5, -3.0]], dtype=torch.float64) + torch.tensor(bev.world["emitter_xy"][0])
    shape, heat = bev.patches(token, xy)
    assert shape.shape == (2, 64, 8, 8) and heat.shape == (2, 32, 8, 8) and shape.dtype == torch.float32
    again, _ = bev.patches(token, xy[1:])
    assert torch.allclose(again[0], shape[1], atol=1e-6)
    # The second patch is the first shifted by one cell (0.5 m) along x: 7 shared columns.
    assert torch.allclose(shape[0, :, :, 1:], shape[1, :, :, :-1], atol=1e-4)
    empty_shape, empty_heat = bev.patches(token, torch.zeros(0, 2))
    assert empty_shape.shape == (0, 64, 8, 8) and empty_heat.shape == (0, 32, 8, 8)
    with pytest.raises(KeyError, match="unknown sample token 'nope'"):
        bev.patches("nope", xy)
    with pytest.raises(ValueError, match=r"shape \[N, 2\]"):
        bev.patches(token, torch.zeros(3))


def test_synthetic_patches_equal_the_renderer_at_their_cells(bev):
    """`patches` renders only the emitters within reach of each patch; `values_at` renders every emitter at
    each point: the two agree at the patch cells, on and between emitters and far from all of them."""
    g = torch.Generator().manual_seed(0)
    for k in (0, 5, 17):
        token = str(bev.world["sample_token"][k])
        lo, hi = bev.world["emitter_offsets"][k], bev.world["emitter_offsets"][k + 1]
        emitters = torch.from_numpy(bev.world["emitter_xy"][lo:hi])
        xy = torch.cat([emitters, emitters[:5] + 3.0 * torch.randn(5, 2, generator=g, dtype=torch.float64),
                        emitters[:1] + 1e3])
        shape, heat = bev.patches(token, xy)
        direct_shape, direct_heat = bev.values_at(token, bev.patch_points(xy).reshape(-1, 2))
        assert torch.allclose(shape.permute(0, 2, 3, 1).reshape(-1, 64), direct_shape, rtol=0, atol=1e-6)
        assert torch.allclose(heat.permute(0, 2, 3, 1).reshape(-1, 32), direct_heat, rtol=0, atol=1e-6)
        assert shape[:len(emitters)].abs().amax() > 0.5  # an emitter's patch carries its signature


@pytest.mark.parametrize("yaw, dtype", [(0.0, np.float32), (0.4, np.float16)])
def test_map_bev_round_trip_of_exported_synthetic_maps(bev, tmp_path, yaw, dtype):
    token = list(bev.index)[3]
    ego = bev.world["emitter_xy"][bev.world["emitter_offsets"][3]]
    res, height, width = 0.5, 40, 48
    origin = ego - np.array([12.0, 10.0])
    shape, heat = bev.render_map(token, origin, height, width, res, yaw)
    write_map(tmp_path / f"{token}.npz", shape.astype(dtype), heat.astype(dtype), res, origin, yaw)
    maps = MapBev(tmp_path, patch_size=8, resolution=res)
    # Queries whose patch cells fall on map cell centres: cell c of the patch on map column j0 + c.
    u, v = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    starts = [(5, 7), (20, 30), (0, 0)]
    xy = torch.tensor(np.array([origin + res * ((j + 3.5) * u + (i + 3.5) * v) for i, j in starts]))
    if yaw == 0.0:  # axis-aligned: the patch grid is the map grid
        got_shape, got_heat = maps.patches(token, xy)
        want_shape, want_heat = bev.patches(token, xy)
        assert torch.allclose(got_shape, want_shape, atol=1e-5) and torch.allclose(got_heat, want_heat, atol=1e-5)
        for n, (i, j) in enumerate(starts):
            assert np.allclose(got_shape[n].numpy(), shape[:, i:i + 8, j:j + 8], atol=1e-6)
    # Between cells the value is the bilinear mix of the 4 neighbouring cells (independent computation).
    i, j, fi, fj = 10, 12, 0.25, 0.6
    point = origin + res * ((j + fj) * u + (i + fi) * v)
    one = MapBev(tmp_path, patch_size=1, resolution=res)
    got, _ = one.patches(token, torch.tensor(point[None]))
    s = shape.astype(np.float32)
    want = ((1 - fi) * ((1 - fj) * s[:, i, j] + fj * s[:, i, j + 1])
            + fi * ((1 - fj) * s[:, i + 1, j] + fj * s[:, i + 1, j + 1]))
    assert np.allclose(got[0, :, 0, 0].numpy(), want, atol=1e-4)
    # Rendered values at the cell centres equal the synthetic renderer's (up to float16 storage).
    direct, _ = bev.values_at(token, torch.tensor(origin + res * (j * u + i * v))[None])
    assert np.allclose(s[:, i, j], direct[0].numpy(), atol=2e-2 if dtype == np.float16 else 1e-6)
    far, far_heat = maps.patches(token, torch.tensor([origin + 500.0]))
    assert torch.count_nonzero(far) == 0 and torch.count_nonzero(far_heat) == 0


def test_map_bev_errors_name_the_sample_file_and_key(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing-dir"):
        MapBev(tmp_path / "missing-dir")
    maps = MapBev(tmp_path)
    with pytest.raises(FileNotFoundError, match=f"sample tok1: {tmp_path / 'tok1.npz'}"):
        maps.patches("tok1", torch.zeros(1, 2))
    good = dict(shape=np.zeros((64, 4, 4), np.float32), heat=np.zeros((32, 4, 4), np.float32),
                resolution=np.float64(0.5), origin=np.zeros(2), yaw=np.float64(0.0))
    np.savez(tmp_path / "good.npz", **good)
    maps.patches("good", torch.zeros(1, 2))  # the first file read fixes the widths: 64 and 32
    np.savez(tmp_path / "wrong_channels.npz", **{**good, "shape": np.zeros((63, 4, 4), np.float32)})
    with pytest.raises(BevMapError, match=r"wrong_channels.npz: array 'shape' has 63 channels, but the maps of "
                                          rf"{tmp_path} have 64 \(good.npz\)"):
        maps.patches("wrong_channels", torch.zeros(1, 2))
    np.savez(tmp_path / "layout.npz", **good, heat_layout=np.array(["car"] * 32))
    with pytest.raises(BevMapError, match=r"layout.npz: 'heat_layout' \('car',.* differs from None of good.npz"):
        maps.patches("layout", torch.zeros(1, 2))
    np.savez(tmp_path / "flat.npz", **{**good, "heat": np.zeros((4, 4), np.float32)})
    with pytest.raises(BevMapError, match=r"flat.npz: array 'heat' must have shape \[C, H, W\]"):
        maps.patches("flat", torch.zeros(1, 2))
    np.savez(tmp_path / "no_origin.npz", **{k: v for k, v in good.items() if k != "origin"})
    with pytest.raises(BevMapError, match="no_origin.npz: missing array 'origin'"):
        maps.patches("no_origin", torch.zeros(1, 2))
    np.savez(tmp_path / "bad_heat.npz", **{**good, "heat": np.zeros((32, 5, 4), np.float32)})
    with pytest.raises(BevMapError, match="bad_heat.npz.*differ"):
        maps.patches("bad_heat", torch.zeros(1, 2))
    with pytest.raises(BevMapError, match=r"x.npz: array 'heat'"):
        write_map(tmp_path / "x.npz", good["shape"], np.zeros((4, 4)), 0.5, (0.0, 0.0))
    with pytest.raises(BevMapError, match=r"y.npz: 'heat_layout' must be 32 strings"):
        write_map(tmp_path / "y.npz", good["shape"], good["heat"], 0.5, (0.0, 0.0), heat_layout=["car"] * 3)


def test_no_bev_has_no_features():
    source = NoBev(patch_size=8)
    shape, heat = source.patches("any", torch.zeros(5, 2))
    assert source.has_features is False and shape.shape == (5, 0, 8, 8) and heat.shape == (5, 0, 8, 8)
    assert SyntheticBev.has_features and MapBev.has_features


WIDE = SyntheticConfig(seed=11, num_train_scenes=1, num_val_scenes=1, num_test_scenes=0, scene_seconds=5.0,
                       bev_shape_channels=256, bev_heat_channels=10)


@pytest.fixture(scope="session")
def wide_bev(tmp_path_factory) -> SyntheticBev:
    return SyntheticBev(generate(tmp_path_factory.mktemp("bev_wide") / "root", WIDE))


def test_synthetic_world_renders_maps_of_any_width(bev, wide_bev, root, tables):
    """A 256/10 world: patches of those widths; heat layout 1 channel per tracking class, 1 objectness, 2
    background only (10 // 8 = 1); a true detection's class channel and the objectness channel carry its
    evidence, the background channels none; the shape signature has unit-variance channels as at 64."""
    assert (bev.shape_channels, bev.heat_channels, bev.heat_layout) == (64, 32, DEFAULT_HEAT_LAYOUT)
    assert wide_bev.heat_layout == (*TRACKING_CLASSES, "objectness", "background", "background")
    assert (wide_bev.shape_channels, wide_bev.heat_channels) == (256, 10)
    assert WIDE.short_hash() != CONFIG.short_hash()
    base = wide_bev.world["signature_base"]
    assert base.shape[1] == 256 and np.allclose((base ** 2).mean(1), 1.0, atol=1e-5)
    # the same scenes and detections as the default-width world: only the maps differ
    assert wide_bev.index == bev.index
    pairs, _, _ = true_detections(root, tables)
    hits, background, objectness = [], [], []
    for det, _ in pairs[:40]:
        shape, heat = wide_bev.patches(det["sample_token"], torch.tensor([det["translation"][:2]]))
        assert shape.shape == (1, 256, 8, 8) and heat.shape == (1, 10, 8, 8)
        centre = heat[0, :, 3:5, 3:5].mean(dim=(1, 2))
        hits.append(TRACKING_CLASSES[int(centre[:7].argmax())] == det["detection_name"])
        objectness.append(float(centre[7]))
        background.append(float(centre[8:].abs().max()))
    # one channel a class (the default averages 4): noisier than at 32, far above chance (1 / 7)
    assert np.mean(hits) > 0.6 and np.median(objectness) > 0.5 and np.median(background) < 0.5 * np.median(objectness)
    token = next(iter(wide_bev.index))
    map_shape, map_heat = wide_bev.render_map(token, (0.0, 0.0), 3, 5, 0.5)
    assert map_shape.shape == (256, 3, 5) and map_heat.shape == (10, 3, 5)


def test_synthetic_heat_layout_and_width_errors():
    assert synthetic_heat_layout(32) == tuple(c for c in TRACKING_CLASSES for _ in range(4)) + ("objectness",) * 4
    assert synthetic_heat_layout(17) == tuple(c for c in TRACKING_CLASSES for _ in range(2)) + ("objectness",) * 2 \
        + ("background",)
    with pytest.raises(ConfigError, match="bev_heat_channels=7: .*at least 8 channels"):
        SyntheticConfig(bev_heat_channels=7)
    with pytest.raises(ConfigError, match="bev_shape_channels must be at least 1"):
        SyntheticConfig(bev_shape_channels=0)
    # the default widths leave the data set hash (the cache folder) as before the fields existed
    assert SyntheticConfig(bev_shape_channels=64, bev_heat_channels=32).short_hash() == SyntheticConfig().short_hash()
    assert SyntheticConfig(bev_heat_channels=10).short_hash() != SyntheticConfig().short_hash()


def test_map_bev_round_trip_of_wide_maps(wide_bev, tmp_path):
    """Maps of 256 shape and 10 heat channels with their heat layout: MapBev declares those widths and layout
    (from the first file, before any patch is read) and its patches at cell centres are the renderer's."""
    tokens = list(wide_bev.index)[:2]
    res, height, width = 0.5, 24, 20
    for token in tokens:
        origin = wide_bev.world["emitter_xy"][wide_bev.world["emitter_offsets"][wide_bev.index[token]]] - 5.0
        shape, heat = wide_bev.render_map(token, origin, height, width, res)
        write_map(tmp_path / f"{token}.npz", shape, heat, res, origin, heat_layout=wide_bev.heat_layout)
    maps = MapBev(tmp_path, patch_size=8, resolution=res)
    assert (maps.shape_channels, maps.heat_channels, maps.heat_layout) == (256, 10, wide_bev.heat_layout)
    for token in tokens:
        _, _, _, origin, _ = maps.load(token)
        xy = torch.tensor(origin + res * np.array([[3.5 + 4, 3.5 + 9], [3.5 + 10, 3.5 + 2]]))
        got_shape, got_heat = maps.patches(token, xy)
        want_shape, want_heat = wide_bev.patches(token, xy)
        assert got_shape.shape == (2, 256, 8, 8) and got_heat.shape == (2, 10, 8, 8)
        assert torch.allclose(got_shape, want_shape, atol=1e-5) and torch.allclose(got_heat, want_heat, atol=1e-5)
    # without a heat_layout array the layout is unknown
    write_map(tmp_path / "plain" / "t.npz", np.zeros((256, 2, 2)), np.zeros((10, 2, 2)), res, (0.0, 0.0))
    assert MapBev(tmp_path / "plain").heat_layout is None
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no <sample_token>.npz map"):
        MapBev(tmp_path / "empty").shape_channels


def test_class_aligned_heat_of_a_10_channel_layout():
    """A detector-like layout: 10 channels, one a tracking class in an order of its own, plus barrier (2),
    traffic_cone (6) and construction_vehicle (9), tied to no tracking class. Class c's channel first, then the
    other classes' in TRACKING_CLASSES order, then channels 2, 6, 9; computed by hand."""
    layout = ("car", "truck", "barrier", "bus", "trailer", "motorcycle", "traffic_cone", "bicycle", "pedestrian",
              "construction_vehicle")
    # TRACKING_CLASSES bicycle bus car motorcycle pedestrian trailer truck own channels 7 3 0 5 8 4 1
    heat = torch.arange(10.0)[None, :, None, None].expand(3, 10, 2, 2).clone()
    aligned = class_aligned_heat(heat, torch.tensor([0, 2, 6]), layout)
    assert aligned[:, :, 0, 1].tolist() == [[7, 3, 0, 5, 8, 4, 1, 2, 6, 9],
                                            [0, 7, 3, 5, 8, 4, 1, 2, 6, 9],
                                            [1, 7, 3, 0, 5, 8, 4, 2, 6, 9]]
    # the synthetic default layout given explicitly: the default permutation
    heat32 = torch.randn(4, 32, 3, 3)
    classes = torch.tensor([0, 3, 6, 4])
    assert torch.equal(class_aligned_heat(heat32, classes, DEFAULT_HEAT_LAYOUT), class_aligned_heat(heat32, classes))
    with pytest.raises(ConfigError, match=r"heat_class_aligned=true needs .* the BEV heat layout is None"):
        class_aligned_heat(heat, torch.tensor([0, 2, 6]), None)
    uneven = ("car", "car") + layout[2:]  # car owns two channels, truck none
    with pytest.raises(ConfigError, match=r"same number of channels; the BEV heat layout is \('car', 'car'"):
        class_aligned_heat(heat, torch.tensor([0, 2, 6]), uneven)
    with pytest.raises(ValueError, match=r"heat patches \[N, 10, S, S\]"):
        class_aligned_heat(heat32, classes, layout)
