"""Figures: eval.render_curves=true draws the devkit's per-class curves from the run's metric data, and
scripts/render_scene.py marks a scene's false positives, misses and identity switches exactly as the evaluator
counts them (a split of one scene: its counts are metrics_summary.json's)."""

import importlib.util
import json
import math
import shutil
import sys
from pathlib import Path

import pytest
from test_eval_cli import SMALL_DATA, compose_eval
from test_train import event_tags

from nebp_lightning.cli import run_eval
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.devkit import evaluate_tracking

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(data_cache, tmp_path_factory):
    """An eval.py run of BP on the one validation scene, fast evaluator, curves drawn."""
    out = tmp_path_factory.mktemp("plots") / "run"
    run_eval(compose_eval(["experiment=bp", *SMALL_DATA, "eval.fast=true", "progress=false",
                           "eval.render_curves=true"], out), out)
    (out / ".hydra").mkdir()  # what Hydra writes for eval.py; render_scene reads the data config from it
    cfg = compose_eval(["experiment=bp", *SMALL_DATA], out)
    from omegaconf import OmegaConf

    OmegaConf.save(cfg, out / ".hydra" / "config.yaml", resolve=True)
    return out


def test_render_curves_draws_every_class_curve_of_the_metric_data(run, monkeypatch):
    import matplotlib.pyplot as plt
    from nuscenes.eval.tracking.constants import LEGACY_METRICS

    from nebp_lightning.eval.curves import render_curves

    assert sorted(p.name for p in (run / "plots").iterdir()) == sorted(["summary.png",
                                                                        *(f"{m}.png" for m in LEGACY_METRICS)])
    assert all(p.read_bytes()[:8] == PNG for p in (run / "plots").iterdir())
    drawn = {}

    def record(path, *args, **kwargs):
        drawn[Path(path).stem] = {line.get_label(): list(line.get_ydata()) for line in plt.gca().lines
                                  if not line.get_label().startswith("_")}  # not the min-recall line

    monkeypatch.setattr(plt, "savefig", record)
    render_curves(run)
    details = json.loads((run / "metrics_details.json").read_text())
    summary = json.loads((run / "metrics_summary.json").read_text())
    from nuscenes.eval.common.config import config_factory

    pretty = config_factory("tracking_nips_2019").pretty_tracking_names
    evaluated = [name for name, value in summary["label_metrics"]["mota"].items() if value is not None
                 and not math.isnan(value)]
    assert len(evaluated) >= 3
    for metric in ("mota", "fp", "ids"):
        curves = drawn[metric]
        assert set(curves) == {pretty[name] for name in evaluated}
        for name in evaluated:
            md = details[name]
            first = next(k for k, c in enumerate(md["confidence"]) if c is not None and not math.isnan(c))
            assert curves[pretty[name]] == pytest.approx(md[metric][first:])  # the recall-ordered values drawn


def test_render_curves_needs_an_evaluation(data_cache, tmp_path):
    cfg = compose_eval(["experiment=bp", *SMALL_DATA, "eval.render_curves=true", "eval.evaluate=false"], tmp_path)
    with pytest.raises(ConfigError, match="eval.render_curves=true draws the evaluation's curves: it needs "
                                          "eval.evaluate=true"):
        run_eval(cfg, tmp_path)
    cfg = compose_eval(["experiment=bp", *SMALL_DATA, "eval.render_curves=yes"], tmp_path)
    with pytest.raises(ConfigError, match=r"eval.render_curves='yes': must be true or false"):
        run_eval(cfg, tmp_path)


def load_script():
    spec = importlib.util.spec_from_file_location("render_scene", ROOT / "scripts" / "render_scene.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def spoiled(run: Path, out: Path) -> Path:
    """The run with its submission spoiled: two car tracks swap identities half way, every fifth box of a
    pedestrian track dropped, a box without a counterpart added to every sample; evaluated again."""
    shutil.copytree(run, out)
    content = json.loads((out / "tracking_results.json").read_text())
    samples = list(content["results"])
    spans: dict[str, list[int]] = {}
    for k, token in enumerate(samples):
        for box in content["results"][token]:
            if box["tracking_name"] == "car":
                spans.setdefault(box["tracking_id"], []).append(k)
    overlapping = [(a, b) for a in spans for b in spans if a < b and len(set(spans[a]) & set(spans[b])) >= 6]
    a, b = overlapping[0]
    middle = sorted(set(spans[a]) & set(spans[b]))[3]
    for k, token in enumerate(samples):
        boxes = []
        for n, box in enumerate(content["results"][token]):
            if k >= middle and box["tracking_id"] in (a, b):
                box["tracking_id"] = b if box["tracking_id"] == a else a
            if box["tracking_name"] == "pedestrian" and n % 5 == 0:
                continue
            boxes.append(box)
        ego = boxes[0]["translation"] if boxes else [0.0, 0.0, 0.0]
        boxes.append({**(boxes[0] if boxes else {}), "sample_token": token, "tracking_name": "car",
                      "tracking_id": f"ghost-{k}", "tracking_score": 0.99,
                      "translation": [ego[0] + 7.0, ego[1] - 7.0, ego[2]], "size": [1.9, 4.5, 1.6],
                      "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "attribute_name": ""})
        content["results"][token] = boxes
    (out / "tracking_results.json").write_text(json.dumps(content))
    import yaml

    from nebp_lightning.data.resolve import resolve_data

    paths = resolve_data(yaml.safe_load((out / ".hydra" / "config.yaml").read_text())["data"])
    evaluate_tracking(out / "tracking_results.json", paths.dataroot, paths.version, paths.split, out, fast=True)
    return out


def test_render_scene_marks_the_evaluators_false_positives_misses_and_switches(run, tmp_path, capsys):
    out = spoiled(run, tmp_path / "spoiled")
    summary = json.loads((out / "metrics_summary.json").read_text())["label_metrics"]
    expected = {name: {key: int(summary[key][name]) for key in ("tp", "fp", "fn", "ids")}
                for name, value in summary["mota"].items() if value is not None and not math.isnan(value)}
    assert sum(c["ids"] for c in expected.values()) > 0 and sum(c["fp"] for c in expected.values()) > 0
    assert sum(c["fn"] for c in expected.values()) > 0
    render = load_script()
    import yaml

    from nebp_lightning.data.nuscenes import load_tables
    from nebp_lightning.data.resolve import resolve_data
    from nebp_lightning.eval.scene_plot import scene_view

    paths = resolve_data(yaml.safe_load((out / ".hydra" / "config.yaml").read_text())["data"])
    nusc = load_tables(paths.dataroot, paths.version)
    sample = nusc.get("sample", next(iter(json.loads((out / "tracking_results.json").read_text())["results"])))
    name = nusc.get("scene", sample["scene_token"])["name"]
    png = tmp_path / "scene.png"
    assert render.main(["--run", str(out), "--scene", name, "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == PNG
    assert scene_view(out, sample["scene_token"]).counts() == expected  # the scene's token works as its name
    printed = capsys.readouterr().out
    total = {key: sum(c[key] for c in expected.values()) for key in ("tp", "fp", "fn", "ids")}
    assert f"{'all':<12}{'':>10}" + "".join(f"{total[k]:>7d}" for k in ("tp", "fp", "fn", "ids")) in printed
    assert f"scene/{name}" in event_tags(out / "tensorboard")


def test_render_scene_of_an_unknown_scene_is_one_line_naming_the_split(run, capsys):
    render = load_script()
    assert render.main(["--run", str(run), "--scene", "no-such-scene"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --scene no-such-scene: no scene of split 'synth_val'")
    assert render.main(["--run", str(run / "nope"), "--scene", "x"]) == 2
    assert "not a run directory" in capsys.readouterr().err
