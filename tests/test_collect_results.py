"""scripts/collect_results.py: rows grouped over seeds, mean and spread, the paired difference to BP, the split
chosen by --split (numbers checked against values computed by hand)."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import yaml

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "collect_results.py"
TRACKER = {"backend": "gaussian", "params": {"detection_prob": 0.9}}


def load_script():
    spec = importlib.util.spec_from_file_location("collect_results", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def summary(amota, amotp=0.5, ids=1, recall=0.9):
    return {"amota": amota, "amotp": amotp, "ids": ids, "recall": recall, "per_class": {}}


def make_run(path, task, seed, overrides, val=None, test=None, split="synth_val", tracker=TRACKER):
    """A run directory as train.py (val and test) or eval.py (val only: the metrics of data.split) writes it."""
    (path / ".hydra").mkdir(parents=True)
    config = {"task_name": task, "seed": seed, "tracker": tracker,
              "data": {"split": split, "test_split": "synth_test"}}
    (path / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    (path / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if val is not None:
        (path / "metrics_summary.json").write_text(json.dumps(summary(*val)))
    if test is not None:
        (path / "test").mkdir()
        (path / "test" / "metrics_summary.json").write_text(json.dumps(summary(*test)))
    return path


@pytest.fixture()
def runs(tmp_path):
    made = []
    for seed, (val, test) in enumerate([(0.905, 0.90), (0.904, 0.91), (0.897, 0.93)]):
        made.append(make_run(tmp_path / f"nebp/{seed}", "nebp_plus", seed,
                             ["experiment=nebp_plus", f"seed={seed}", f"hydra.run.dir=x{seed}"],
                             val=(val, 0.48 + 0.01 * seed, seed, 0.9), test=(test, 0.47, 2 * seed, 0.92)))
    for seed, test in enumerate([0.91, 0.92]):  # another setting: its own row
        made.append(make_run(tmp_path / f"u/{seed}", "nebp_plus", seed,
                             ["experiment=nebp_plus", "model.loss.u=0.1", f"seed={seed}"], val=(0.9,), test=(test,)))
    # BP: one eval.py run on the test split (data.split=synth_test), one on the validation split
    made.append(make_run(tmp_path / "bp_test", "bp", 0, ["experiment=bp", "data.split=synth_test"],
                         val=(0.88,), split="synth_test"))
    made.append(make_run(tmp_path / "bp_val", "bp", 0, ["experiment=bp"], val=(0.886,)))
    return made


def test_mean_standard_deviation_and_t_interval_by_hand():
    collect = load_script()
    mean, std = collect.mean_std([0.90, 0.91, 0.93])
    assert mean == pytest.approx(0.9133333333)
    # deviations -0.013333, -0.003333, 0.016667: sum of squares 0.00046667 / (3 - 1) -> sqrt = 0.0152753
    assert std == pytest.approx(0.0152753, abs=1e-7)
    # t(0.975, 2) = 4.302653: 4.302653 * 0.0152753 / sqrt(3) = 0.0379460
    assert collect.t_half_width(std, 3) == pytest.approx(0.0379460, abs=1e-6)
    single_mean, single_std = collect.mean_std([0.5])
    assert single_mean == 0.5 and math.isnan(single_std) and math.isnan(collect.t_half_width(single_std, 1))


def test_rows_group_seeds_and_pair_with_bp_on_the_test_split(runs):
    collect = load_script()
    loaded = [collect.load_run(r, "test") for r in runs]
    assert loaded[-1] is None  # the BP run on the validation split has no test metrics
    rows = {row.label: row for row in collect.table_rows([r for r in loaded if r is not None])}
    assert set(rows) == {"bp", "nebp_plus", "nebp_plus model.loss.u=0.1"}
    nebp = rows["nebp_plus"]
    assert nebp.split == "synth_test" and nebp.seeds == [0, 1, 2]
    assert nebp.amota[0] == pytest.approx(0.9133333333) and nebp.amota[1] == pytest.approx(0.0152753, abs=1e-7)
    assert nebp.ids == pytest.approx(2.0)  # mean of 0, 2, 4
    # the single BP run of the split pairs with every seed: differences 0.02, 0.03, 0.05
    assert nebp.delta == pytest.approx([0.02, 0.03, 0.05])
    mean, std = collect.mean_std(nebp.delta)
    assert mean == pytest.approx(0.0333333333) and std == pytest.approx(0.0152753, abs=1e-7)
    assert rows["nebp_plus model.loss.u=0.1"].delta == pytest.approx([0.03, 0.04])
    assert rows["bp"].delta == []
    table = collect.format_table(list(rows.values()))
    assert "| nebp_plus | synth_test | 0,1,2 | 0.9133 +- 0.0153 | +0.0333 +- 0.0153 [-0.0046, +0.0713] (n=3) |" \
        in table


def test_validation_split_and_pairing_by_seed(tmp_path):
    collect = load_script()
    runs = [make_run(tmp_path / f"n{s}", "nebp_plus", s, ["experiment=nebp_plus", f"seed={s}"],
                     val=(v,), test=(0.5,)) for s, v in enumerate([0.90, 0.92])]
    # particle BP depends on the seed: one BP run per seed, each pairs with the same seed only
    runs += [make_run(tmp_path / f"b{s}", "bp", s, ["experiment=bp", f"seed={s}"], val=(v,))
             for s, v in enumerate([0.89, 0.88])]
    # a BP run with another tracker configuration is no baseline for these rows
    runs.append(make_run(tmp_path / "other", "bp", 0, ["experiment=bp", "tracker=particle"], val=(0.1,),
                         tracker={"backend": "particle"}))
    rows = {row.label: row for row in collect.table_rows([collect.load_run(r, "val") for r in runs])}
    assert rows["nebp_plus"].split == "synth_val"
    assert rows["nebp_plus"].delta == pytest.approx([0.01, 0.04])
    assert rows["bp"].seeds == [0, 1] and rows["bp tracker=particle"].seeds == [0]


def test_command_line_prints_the_table_and_names_runs_without_metrics(runs, capsys):
    collect = load_script()
    table = collect.main([str(r) for r in runs])
    assert table.splitlines()[0].startswith("| row | split | seeds | AMOTA |")
    assert "bp_val" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no run directory"):
        collect.main([str(runs[-1])])


def test_a_key_added_to_the_tracker_config_between_runs_does_not_break_the_pairing(tmp_path):
    """A BP run made before a config key existed still pairs; a shared key with another value does not."""
    collect = load_script()
    older = {**TRACKER, "params": {**TRACKER["params"], "gate_sigma": 5.0}}
    newer = {**older, "estimate_outliers": False, "params": {**older["params"], "lazy_births": True}}
    older["params"]["num_particles"] = 1000  # an older config set what the gaussian backend ignores; now null
    newer["params"]["num_particles"] = None
    gate4 = {**older, "params": {**older["params"], "gate_sigma": 4.0}}
    runs = [make_run(tmp_path / "n0", "nebp_plus", 0, ["experiment=nebp_plus"], val=(0.91,), tracker=newer),
            make_run(tmp_path / "g4", "bp", 0, ["experiment=bp", "tracker.params.gate_sigma=4"], val=(0.5,),
                     tracker=gate4),
            make_run(tmp_path / "b0", "bp", 0, ["experiment=bp"], val=(0.89,), tracker=older)]
    rows = {row.label: row for row in collect.table_rows([collect.load_run(r, "val") for r in runs])}
    assert rows["nebp_plus"].delta == pytest.approx([0.02])  # paired with b0, not with the gate-4 run
    assert collect.same_tracker(json.dumps(older), json.dumps(newer))
    assert not collect.same_tracker(json.dumps(older), json.dumps(gate4))
    assert not collect.same_tracker(json.dumps(older), json.dumps({**older, "backend": "particle"}))


def test_classes_adds_each_class_mean_amota(tmp_path):
    """--classes: one column per class, the mean over a row's seeds of the devkit's label_metrics AMOTA; a class
    a row's runs do not report shows "-"."""
    collect = load_script()
    runs = []
    for seed, (bus, car) in enumerate([(0.80, 0.90), (0.90, 0.94)]):
        run = make_run(tmp_path / f"n{seed}", "nebp_plus", seed, ["experiment=nebp_plus", f"seed={seed}"],
                       val=(0.9,), test=(0.85,))
        metrics = json.loads((run / "test" / "metrics_summary.json").read_text())
        metrics["label_metrics"] = {"amota": {"bus": bus, "car": car}}
        (run / "test" / "metrics_summary.json").write_text(json.dumps(metrics))
        runs.append(run)
    bp = make_run(tmp_path / "bp", "bp", 0, ["experiment=bp", "data.split=synth_test"], val=(0.84,),
                  split="synth_test")
    metrics = json.loads((bp / "metrics_summary.json").read_text())
    metrics["label_metrics"] = {"amota": {"car": 0.91}}
    (bp / "metrics_summary.json").write_text(json.dumps(metrics))
    table = collect.main([*map(str, runs), str(bp), "--classes"])
    lines = table.splitlines()
    assert lines[0].endswith("| recall | bus | car |")
    assert lines[2].startswith("| bp |") and lines[2].endswith("| - | 0.910 |")
    assert lines[3].startswith("| nebp_plus |") and lines[3].endswith("| 0.850 | 0.920 |")
    assert "| bus |" not in collect.main([*map(str, runs), str(bp)]).splitlines()[0]


def test_plot_draws_each_rows_class_amota_side_by_side(tmp_path, monkeypatch):
    """--plot PNG: a group per class (the overall AMOTA first), one bar per row at its mean over seeds."""
    import matplotlib.pyplot as plt

    collect = load_script()
    runs = []
    for seed, (bus, car) in enumerate([(0.80, 0.90), (0.90, 0.94)]):
        run = make_run(tmp_path / f"n{seed}", "nebp_plus", seed, ["experiment=nebp_plus", f"seed={seed}"],
                       val=(0.9,), test=(0.85 + seed / 100,))
        metrics = json.loads((run / "test" / "metrics_summary.json").read_text())
        metrics["label_metrics"] = {"amota": {"bus": bus, "car": car}}
        (run / "test" / "metrics_summary.json").write_text(json.dumps(metrics))
        runs.append(run)
    bp = make_run(tmp_path / "bp", "bp", 0, ["experiment=bp", "data.split=synth_test"], val=(0.84,),
                  split="synth_test")
    metrics = json.loads((bp / "metrics_summary.json").read_text())
    metrics["label_metrics"] = {"amota": {"car": 0.91}}
    (bp / "metrics_summary.json").write_text(json.dumps(metrics))
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure main() closes
    png = tmp_path / "plots" / "amota.png"
    collect.main([*map(str, runs), str(bp), "--plot", str(png)])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (fig,) = figures
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["overall", "bus", "car"]
    from matplotlib.container import BarContainer

    bars = {}
    for container in (c for c in ax.containers if isinstance(c, BarContainer)):
        bars[container.get_label()] = [round(p.get_height(), 6) for p in container.patches]
    assert bars["bp"][0] == 0.84 and math.isnan(bars["bp"][1]) and bars["bp"][2] == 0.91
    assert bars["nebp_plus"] == [0.855, 0.85, 0.92]  # the means over the two seeds


def test_a_checkpoint_evaluation_pairs_by_the_seed_and_tracker_it_ran_with(tmp_path):
    """eval.py with ckpt_path: .hydra/config.yaml holds the config's seed and tracker, checkpoint_settings.json
    those the run used (the checkpoint's where the command line left them), and the pairing reads the latter."""
    collect = load_script()
    outliers = {**TRACKER, "estimate_outliers": True}
    run = make_run(tmp_path / "ckpt", "nebp_plus", 0, ["experiment=nebp_plus", "ckpt_path=RUN"], val=(0.93,),
                   split="synth_test", tracker={**TRACKER, "estimate_outliers": False})
    (run / "checkpoint_settings.json").write_text(json.dumps({"checkpoint": "RUN/checkpoints/epoch_005.ckpt",
                                                              "seed": 2, "tracker": outliers,
                                                              "from_command_line": []}))
    baselines = [make_run(tmp_path / "bp", "bp", 0, ["experiment=bp", "data.split=synth_test"], val=(0.90,),
                          split="synth_test", tracker={**TRACKER, "estimate_outliers": False}),
                 make_run(tmp_path / "bp_outliers", "bp", 0, ["experiment=bp", "data.split=synth_test",
                                                              "tracker.estimate_outliers=true"], val=(0.92,),
                          split="synth_test", tracker=outliers)]
    # Hydra saves the BP run's config with its interpolations as written, the checkpoint run holds values
    config_file = tmp_path / "bp_outliers" / ".hydra" / "config.yaml"
    config = yaml.safe_load(config_file.read_text())
    config["data"]["roi_half_width"] = 54.0
    config["tracker"]["params"]["roi_half_width"] = "${data.roi_half_width}"
    config_file.write_text(yaml.safe_dump(config))
    outliers["params"] = {**outliers["params"], "roi_half_width": 54.0}
    (run / "checkpoint_settings.json").write_text(json.dumps({"checkpoint": "RUN/checkpoints/epoch_005.ckpt",
                                                              "seed": 2, "tracker": outliers,
                                                              "from_command_line": []}))
    loaded = collect.load_run(run, "test")
    assert loaded.seed == 2 and json.loads(loaded.tracker) == outliers
    assert json.loads(collect.load_run(tmp_path / "bp_outliers", "test").tracker) == outliers
    rows = {row.label: row for row in collect.table_rows([collect.load_run(r, "test") for r in [run, *baselines]])}
    assert rows["nebp_plus"].seeds == [2]
    assert rows["nebp_plus"].delta == pytest.approx([0.01])  # against BP with the outlier noise, not 0.03
