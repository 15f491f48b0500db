"""NEBP+ training end to end on a tiny generated data set: fast_dev_run, gradients through the unrolled data
association, train -> checkpoint -> eval.py, resume, a two-value multirun and a 2-process DDP run."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from nebp_lightning.cli import CONFIG_DIR, make_datamodule, run_train, to_plain
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.hparams import AXES, LEADING, METRIC_TAGS
from test_eval_cli import hparams_table

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1", "data.synthetic.num_test_scenes=1",
    "data.synthetic.scene_seconds=6", "data.synthetic.objects_per_scene=12", "data.window_length=4",
    "trainer.max_epochs=1", "progress=false", "trainer.enable_progress_bar=false",
]


def tracker(backend):
    """The overrides selecting a backend (the particle one with few particles)."""
    return [f"tracker={backend}", *(["tracker.params.num_particles=100"] if backend == "particle" else [])]


def compose_train(overrides, out_dir):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=[*TINY, f"paths.output_dir={out_dir}", f"paths.root_dir={ROOT}",
                                           *overrides])


def no_bev_module_and_window(overrides, tmp_path):
    """(cfg, module, first training window) of a no-BEV training config, the module built as train.py builds it
    (with an init bias that puts f_rho and D_Far's logit away from their plain-BP start)."""
    import hydra

    cfg = compose_train(["experiment=nebp_plus_heldout", "data.bev=none", *overrides], tmp_path)
    datamodule = make_datamodule(cfg)
    datamodule.setup("fit")
    module = hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker), class_params={},
                                     bev_available=False, init_bias={"affinity": 0.5, "false_alarm": 0.0})
    return cfg, module, next(iter(datamodule.train_dataloader()))


def run_cli(script, args, cache, timeout=600):
    env = {**os.environ, "NEBP_DATA_CACHE": str(cache), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(ROOT / script), *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f"{script} {args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc


def event_tags(directory):
    from tensorboard.backend.event_processing import event_file_loader

    tags = set()
    for path in directory.glob("events.out.tfevents.*"):
        for event in event_file_loader.LegacyEventFileLoader(str(path)).Load():
            tags.update(value.tag for value in event.summary.value)
    return tags


@pytest.mark.parametrize("backend", ["gaussian", "particle"])
def test_fast_dev_run_trains_and_validates(backend, data_cache, tmp_path):
    cfg = compose_train(["experiment=nebp_plus", "debug=fdr", *tracker(backend)], tmp_path)
    metrics = run_train(cfg, tmp_path)
    assert 0.0 <= metrics["amota"] <= 1.0


def test_training_at_other_bev_widths_builds_the_encoder_of_the_data(data_cache, tmp_path):
    """Maps of 256 shape and 10 heat channels (one per tracking class, one objectness, two background): the
    encoder reads those widths, still gives the paper's 64 and 32 features (heat channels aligned to the
    box's class), the module records the widths and layout for the checkpoint, and a training step runs."""
    from nebp_lightning.cli import build_training

    cfg = compose_train(["experiment=nebp_plus", "debug=fdr", "data.synthetic.bev_shape_channels=256",
                         "data.synthetic.bev_heat_channels=10", "model.networks.encoder.heat_class_aligned=true"],
                        tmp_path)
    _, model, *_ = build_training(cfg, tmp_path / "built")
    encoder = model.networks.encoder
    assert encoder.shape.conv[0].in_channels == 256 and encoder.heat.conv[0].in_channels == 10
    shape, heat = model.networks.encode(torch.randn(3, 256, 8, 8), torch.randn(3, 10, 8, 8), torch.tensor([0, 2, 6]))
    assert shape.shape == (3, 64) and heat.shape == (3, 32)
    assert (model.hparams.shape_channels, model.hparams.heat_channels) == (256, 10)
    assert model.hparams.heat_layout == [*TRACKING_CLASSES, "objectness", "background", "background"]
    metrics = run_train(cfg, tmp_path)
    assert 0.0 <= metrics["amota"] <= 1.0


def test_data_without_bev_features_trains_without_shape_and_heat(data_cache, tmp_path):
    cfg = compose_train(["experiment=nebp_plus", "debug=fdr", "data.bev=none"], tmp_path)
    with pytest.warns(UserWarning, match="no BEV feature maps"):
        metrics = run_train(cfg, tmp_path)
    assert 0.0 <= metrics["amota"] <= 1.0


@pytest.mark.parametrize("backend", ["gaussian", "particle"])
def test_gradients_reach_every_network_parameter_through_the_unrolled_association(backend, data_cache, tmp_path):
    import hydra

    cfg = compose_train(["experiment=nebp_plus", *tracker(backend)], tmp_path)
    datamodule = make_datamodule(cfg)
    datamodule.setup("fit")
    module = hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker), class_params={},
                                     bev_available=True, init_bias={"affinity": 0.5, "false_alarm": 0.0})
    from nebp_lightning.lit.enhancer import make_bev_source

    module.bev = make_bev_source(datamodule.bev, datamodule.dataroot)
    window = next(iter(datamodule.train_dataloader()))
    module.unroll(window)
    # The existence probabilities after the window depend on the networks only through the enhanced
    # messages and the data-association iterations of every frame.
    existence = sum(t.pos.existence.sum() for t in module.tracker.trackers.values())
    module.zero_grad()
    existence.backward()
    for name, parameter in module.named_parameters():
        assert parameter.grad is not None, f"{name}: no gradient"
        assert torch.isfinite(parameter.grad).all(), f"{name}: non-finite gradient"
        assert parameter.grad.abs().sum() > 0, f"{name}: zero gradient"


@pytest.mark.parametrize("cross", [False, True])
def test_the_clutter_network_learns_from_l_c_alone_at_its_own_rate(data_cache, tmp_path, cross):
    """model/networks/clutter=intensity: the window's loss gains L_C, which alone gives D_Clu gradients (its
    weight enters the messages detached, so L_F's gradient does not reach it); D_Clu trains at its own rate
    (model.networks.clutter.lr); NEBP's networks have no clutter network and the config check says so.
    clutter.cross adds the cross-class proximity to D_Clu's inputs (against the other classes' POs of the step)."""
    from nebp_lightning.errors import ConfigError
    from nebp_lightning.nn.features import CROSS_WIDTH
    from nebp_lightning.schema import check_config

    cfg, module, window = no_bev_module_and_window(["model.networks.affinity=null", "model/networks/clutter=intensity",
                                                    f"model.networks.clutter.cross={str(cross).lower()}",
                                                    "model.loss.clutter_reference_points=16",
                                                    "model.networks.clutter.lr=0.05"], tmp_path)
    assert module.networks.clutter.net[0].in_features == 3 + CROSS_WIDTH * cross + len(TRACKING_CLASSES)
    terms = module.unroll(window)
    assert {"L_F", "L_C", "loss"} <= set(terms) and float(terms["L_C"].detach()) > 0
    torch.testing.assert_close(terms["loss"], terms["L_F"] + terms["L_C"])
    clutter = list(module.networks.clutter.parameters())
    module.zero_grad()
    terms["L_F"].backward(retain_graph=True)
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in clutter)
    terms["L_C"].backward()
    assert sum(float(p.grad.abs().sum()) for p in clutter) > 0
    groups = module.parameter_groups()
    own = [g for g in groups if {id(p) for p in g["params"]} == {id(p) for p in clutter}]
    assert len(own) == 1 and own[0]["lr"] == 0.05
    assert sum(len(g["params"]) for g in groups) == len(list(module.parameters()))
    with pytest.raises(ConfigError, match=r"^model\.networks\.clutter: unknown key"):
        check_config(compose_train(["experiment=nebp", "+model/networks/clutter=intensity"], tmp_path), "train")


def test_multirun_trains_checkpoints_reports_held_out_and_eval_and_resume_reproduce(data_cache, tmp_path):
    """train.py -m over two loss weights (one process), then eval.py of run 0's best checkpoint and a resume of
    its last one. train.py's single-run mode as users start it is test_ddp_two_processes."""
    sweep = tmp_path / "sweep"
    with_progress = [o for o in TINY if o != "trainer.enable_progress_bar=false"]
    proc = run_cli("train.py", ["-m", "experiment=nebp_plus", "model.loss.u=0.5,1.0", *with_progress,
                                f"hydra.sweep.dir={sweep}"], data_cache)
    # stderr is a pipe: the training progress is a line at each epoch's end (after its validation) and every
    # 30 s, not redraws
    epoch_ends = [line for line in proc.stderr.splitlines()
                  if line.startswith("Epoch 0: step 6/6, ") and "val/amota=" in line]
    assert "\r" not in proc.stderr and len(epoch_ends) == 2, proc.stderr[-3000:]
    # every Lightning message once (its own console handler dropped: one line per trainer and job)
    assert (proc.stdout + proc.stderr).count("GPU available: False") == 2, proc.stdout[-3000:]
    runs = sorted(p for p in sweep.iterdir() if p.is_dir() and p.name[0].isdigit())
    # <n>_<task>_<overrides> (this many overrides are cut to 120 characters and a hash)
    assert [p.name[:12] for p in runs] == ["0_nebp_plus_", "1_nebp_plus_"] and runs[0].name != runs[1].name
    assert not any(set(p.name) & set("=,") for p in runs), [p.name for p in runs]  # key@value+key@value
    for run, u in zip(runs, (0.5, 1.0)):
        overrides = (run / ".hydra" / "overrides.yaml").read_text()
        assert f"model.loss.u={u}" in overrides
        assert list((run / "tensorboard").glob("events.out.tfevents.*"))
        assert list((run / "val").glob("epoch_*/metrics_summary.json"))

    out = runs[0]  # model.loss.u=0.5 is the default: the run of `train.py experiment=nebp_plus`
    # the run's log: the epoch's line, each stage with its time, the metrics tables (what the console shows)
    run_log = (out / "train.log").read_text()
    assert re.search(r"epoch 0: step 6, .*train/loss=\d\.\d+.*, val/amota=0\.\d+", run_log), run_log[-3000:]
    assert re.search(r"estimating per-class BP parameters from split 'synth_train' .*: done in \d+\.\d s", run_log)
    assert re.search(r"held-out test split 'synth_test':\nclass +amota +amotp +mota +ids +recall\noverall +0\.\d{3} ",
                     run_log), run_log[-3000:]
    assert "validation split 'synth_val' (checkpoint selection):\nclass" in run_log and "results in " in run_log
    for name in ("tracking_results.json", "metrics_summary.json", "class_params.yaml"):
        assert (out / name).is_file(), name
    tags = event_tags(out / "tensorboard")
    for tag in ("train/L_A1_epoch", "train/L_A2_epoch", "train/L_F1_epoch", "train/L_F2_epoch", "val/amota",
                "val_amota/car", "fusion_weight/bp", "val/bev_tracks", "_hparams_/experiment", "hp/amota",
                "test/amota", "test/ids", "val/f_omega_auc", "val/score_auc", "val/f_rho_auc", "val/L_F", "val/L_A"):
        assert tag in tags, f"{tag} not logged to TensorBoard"
    # the HPARAMS tab: the same leading columns and metric columns as eval.py's runs (one table with BP)
    columns, values, metric_columns, _ = hparams_table(out / "tensorboard")
    assert columns[:len(LEADING)] == list(LEADING) and metric_columns == list(METRIC_TAGS)
    proposed = {"features": "affinity[motion,box,shape,heat,bp]+false_alarm", "u": 0.5, "lr": 3e-4,
                "backend": "gaussian", "particles": None, "seed": 0, "tags": "nebp_plus"}
    assert {k: values.get(k) for k in AXES} == proposed
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert 0.0 <= summary["amota"] <= 1.0
    assert summary["evaluator"] == "fast"  # train.yaml validates with eval.fast=true
    last = out / "checkpoints" / "last.ckpt"
    assert last.is_file()
    # The held-out report: the checkpoint selected on synth_val, tracked on synth_test.
    for name in ("tracking_results.json", "metrics_summary.json", "tracking_stats.json"):
        assert (out / "test" / name).is_file(), name
    held_out = json.loads((out / "test" / "metrics_summary.json").read_text())
    test_tokens = set(json.loads((out / "test" / "tracking_results.json").read_text())["results"])
    assert not test_tokens & set(json.loads((out / "tracking_results.json").read_text())["results"])
    (best,) = (out / "checkpoints").glob("epoch_*.ckpt")
    assert json.loads((out / "selected_checkpoint.json").read_text())["checkpoint"] == str(best)  # for a sweep

    # eval.py reports any split; on synth_test with the selected checkpoint it is train.py's held-out report.
    # ckpt_path=OUT, the run directory, is the checkpoint it selected; a sweep's job directory names its
    # overrides without `=` or `,`: the path works as typed, unquoted
    evaluated = tmp_path / "eval"
    proc = run_cli("eval.py", ["experiment=nebp_plus", f"ckpt_path={out}", *TINY[:5], "data.split=synth_test",
                               "progress=false", "eval.fast=true", f"hydra.run.dir={evaluated}"], data_cache)
    # the settings a trained model keeps, and where each came from, one line each
    for line in (f"ckpt_path={out}: the checkpoint the run selected on validation, {best}",
                 "tracker.backend=gaussian from the checkpoint", "seed=0 from the checkpoint",
                 "data: split 'synth_test' of", "BP parameters and input stage from the checkpoint"):
        assert line in proc.stdout, (line, proc.stdout[-3000:])
    for name in ("tracking_results.json", "metrics_summary.json", "tracking_stats.json"):
        assert (evaluated / name).is_file(), name
    eval_log = (evaluated / "eval.log").read_text()
    assert re.search(r"evaluating split 'synth_test' with the fast devkit-exact evaluator: done in \d+\.\d s", eval_log)
    assert "metrics of split 'synth_test':\nclass" in eval_log
    assert json.loads((evaluated / "metrics_summary.json").read_text())["evaluator"] == "fast"
    assert json.loads((evaluated / "metrics_summary.json").read_text())["amota"] == held_out["amota"]
    assert set(json.loads((evaluated / "tracking_results.json").read_text())["results"]) == test_tokens
    stats = json.loads((evaluated / "tracking_stats.json").read_text())
    assert stats["frames"] == 12 and stats["frames_per_second"] > 0
    columns, values, _, tags = hparams_table(evaluated / "tensorboard")  # the checkpoint's settings, test/* columns
    assert columns[:len(LEADING)] == list(LEADING) and {k: values.get(k) for k in AXES} == proposed
    assert values["task"] == "nebp_plus" and "test/amota" in tags

    resumed = tmp_path / "resumed"  # in this process (a process start costs more than the epoch)
    run_train(compose_train(["experiment=nebp_plus", "trainer.max_epochs=2", f"ckpt_path='{last}'",
                             "final_validation=false"], resumed), resumed)
    state = torch.load(resumed / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    first = torch.load(last, map_location="cpu", weights_only=False)
    # last.ckpt holds the last epoch whether or not it improved on the best
    assert state["epoch"] == 1 and state["global_step"] == 2 * first["global_step"]
    assert len(list((resumed / "checkpoints").glob("*.ckpt"))) == 2  # the best and the last


@pytest.mark.parametrize("override,message", [
    ("data.test_split=synth_val", "data.test_split='synth_val' is also data.split or data.train_split"),
    ("data.synthetic.num_test_scenes=0", "data.test_split='synth_test': split 'synth_test': none of its 0 scenes"),
    ("+oracle.affinity=true", "experiment=oracle .* has nothing to train"),
])
def test_a_held_out_split_that_is_not_held_out_fails_before_training(override, message, data_cache, tmp_path):
    cfg = compose_train(["experiment=nebp_plus", override], tmp_path)
    with pytest.raises(ValueError, match=message):
        run_train(cfg, tmp_path)
    assert not (tmp_path / "checkpoints").exists()


@pytest.mark.slow
def test_ddp_two_processes(data_cache, tmp_path):
    out = tmp_path / "ddp"
    run_cli("train.py", ["experiment=nebp_plus", *TINY, "data.synthetic.num_val_scenes=2", "trainer=ddp",
                         f"hydra.run.dir={out}"], data_cache)
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert 0.0 <= summary["amota"] <= 1.0
    submission = json.loads((out / "tracking_results.json").read_text())
    # Each rank tracks one of the two validation scenes; both ranks' boxes are gathered into one submission.
    scene_of = {}
    for token, boxes in submission["results"].items():
        for box in boxes:
            scene_of.setdefault(box["tracking_id"].split("-")[0], set()).add(token)
    assert len(scene_of) == 2, sorted(scene_of)
