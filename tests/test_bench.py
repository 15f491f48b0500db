"""scripts/bench_tracker.py end to end on a tiny synthetic data set (no timing assertions)."""

import importlib.util
import json
from pathlib import Path

import pytest

from nebp_lightning.data.synthetic import TRAIN_SPLIT, VAL_SPLIT, SyntheticConfig, detections_path, ensure_dataset

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_tracker.py"


def load_script():
    spec = importlib.util.spec_from_file_location("bench_tracker", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    config = SyntheticConfig(num_train_scenes=1, num_val_scenes=1, num_test_scenes=0, scene_seconds=5,
                             objects_per_scene=10)
    return ensure_dataset(config, tmp_path_factory.mktemp("bench") / "root")


def test_benchmark_runs_end_to_end_and_writes_json_and_markdown(tiny_root, tmp_path):
    bench = load_script()
    have_stonesoup = importlib.util.find_spec("stonesoup") is not None
    out = tmp_path / "bench"
    report = bench.main([
        "--dataroot", str(tiny_root), "--version", "v1.0-synthetic", "--split", VAL_SPLIT,
        "--detections", str(detections_path(tiny_root, VAL_SPLIT)), "--train-split", TRAIN_SPLIT,
        "--train-detections", str(detections_path(tiny_root, TRAIN_SPLIT)), "--particles", "1000",
        "--scaling", "10", "--scaling-particles", "100", "--seeds", "2", "--repeats", "2", "--in-process", "--out", str(out),
    ])
    stored = json.loads((out / "bench.json").read_text())
    names = [row["name"] for row in stored["rows"]]
    assert names == ["particle-1000", "gaussian", "greedy"] + (["stonesoup"] if have_stonesoup else [])
    assert stored["reference"] == "particle-1000" and report["reference"] == "particle-1000"
    # Two Monte Carlo runs of the particle configuration, summarised in its row by their mean and range.
    runs = {row["name"]: row for row in stored["runs"]}
    assert {"particle-1000-seed0", "particle-1000-seed1"} <= set(runs)
    particle = stored["rows"][0]
    assert particle["amota_runs"] == [runs["particle-1000-seed0"]["amota"], runs["particle-1000-seed1"]["amota"]]
    assert abs(particle["amota"] - sum(particle["amota_runs"]) / 2) < 1e-12
    assert stored["data"]["frames"] == 10 and stored["machine"]["threads"] == 1
    for row in stored["rows"]:
        assert 0.0 <= row["amota"] <= 1.0 and row["ids"] >= 0, row
        assert row["frames"] == 10 and row["frames_per_second"] > 0 and row["peak_rss_mb"] > 0
        assert row["ms_p95"] >= row["ms_median"] > 0
        assert Path(row["submission"]).is_file()
    for run in stored["runs"]:  # frames/s is that of the fastest of the two timed repetitions
        assert len(run["frames_per_second_runs"]) == 2
        assert abs(run["frames_per_second"] - max(run["frames_per_second_runs"])) < 1e-9 * run["frames_per_second"]
    # Our trackers beat the greedy baseline on these detections (it keeps no coasting belief).
    amota = {row["name"]: row["amota"] for row in stored["rows"]}
    assert amota["particle-1000"] > amota["greedy"] and amota["gaussian"] > amota["greedy"]
    assert [(s["objects"], s["backend"]) for s in stored["scaling"]] == [(10, "particle"), (10, "gaussian")]
    table = (out / "bench.md").read_text()
    assert "| BP particle 1000 particles |" in table and "| greedy NN (baseline" in table
    assert ", 2 seeds) |" in table
    assert ("Stone Soup KF + JPDA" in table) == have_stonesoup
    if not have_stonesoup:
        assert any("stonesoup not installed" in note for note in stored["notes"])


def test_stonesoup_peer_without_the_extra_says_how_to_install(monkeypatch):
    import builtins

    from nebp_lightning.baselines import stonesoup_jpda

    real_import = builtins.__import__

    def no_stonesoup(name, *args, **kwargs):
        if name == "stonesoup" or name.startswith("stonesoup."):
            raise ImportError("No module named 'stonesoup'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_stonesoup)
    with pytest.raises(ImportError, match=r"nebp-lightning\[bench\]"):
        stonesoup_jpda.StoneSoupJpdaTracker({})
