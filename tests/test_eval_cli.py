"""eval.py's task: the BP tracker on a small generated data set, and clear errors on bad configs."""

import json
import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from nebp_lightning.cli import CONFIG_DIR, run_eval
from test_collect_results import load_script
from nebp_lightning.nn.nebp_plus import TABLE_II_ROWS

ROOT = Path(__file__).resolve().parents[1]
SMALL_DATA = ["data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1",
              "data.synthetic.num_test_scenes=1", "data.synthetic.scene_seconds=8",
              "data.synthetic.objects_per_scene=16"]


def compose_eval(overrides, out_dir):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("eval", overrides=[f"paths.output_dir={out_dir}", f"paths.root_dir={ROOT}", *overrides])


def test_eval_bp_writes_the_three_files_and_a_plausible_amota(data_cache, tmp_path, capsys):
    """eval.py's task in this process (eval.py itself runs in test_train and test_user_errors)."""
    out = tmp_path / "run"
    run_eval(compose_eval(["experiment=bp", *SMALL_DATA, "progress=false"], out), out)
    printed = capsys.readouterr().out
    assert "amota" in printed and "frames/s" in printed
    submission = json.loads((out / "tracking_results.json").read_text())
    assert len(submission["results"]) == 16  # every sample token of the 8 s validation scene at 2 Hz
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert 0.5 < summary["amota"] <= 1.0, summary["amota"]  # BP on a near-model detector tracks well
    assert summary["evaluator"] == "devkit"  # eval.py defaults to the official devkit (eval.fast=false)
    stats = json.loads((out / "tracking_stats.json").read_text())
    assert set(stats) == {"frames", "tracking_seconds", "frames_per_second", "peak_rss_mb"}
    assert stats["frames"] == 16 and stats["frames_per_second"] > 0 and stats["peak_rss_mb"] > 0
    assert (out / "class_params.yaml").is_file()  # estimated from the train split before tracking


def test_nuscenes_data_without_paths_is_a_clear_error(tmp_path):
    cfg = compose_eval(["experiment=bp", "data=nuscenes"], tmp_path)
    with pytest.raises(ValueError, match=r"data=nuscenes needs .*data.dataroot.*data.detections"):
        run_eval(cfg, tmp_path)


def test_nuscenes_data_root_that_does_not_exist(tmp_path):
    cfg = compose_eval(["experiment=bp", "data=nuscenes", f"data.dataroot={tmp_path / 'nope'}",
                        "data.version=v1.0-mini", "data.split=mini_val", f"data.detections={tmp_path / 'd.json'}"],
                       tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        run_eval(cfg, tmp_path)


def test_a_trained_experiment_needs_a_checkpoint(tmp_path):
    cfg = compose_eval(["experiment=nebp_plus"], tmp_path)
    with pytest.raises(ValueError, match="needs ckpt_path"):
        run_eval(cfg, tmp_path)


def test_unknown_tracker_parameter_names_the_key(data_cache, tmp_path):
    cfg = compose_eval(["experiment=bp", "+tracker.classes.car.detection_probability=0.5", *SMALL_DATA,
                        "tracker.estimate=false"], tmp_path)
    with pytest.raises(ValueError, match="unknown tracker parameter.*detection_probability"):
        run_eval(cfg, tmp_path)


@pytest.mark.parametrize("row", sorted(set(TABLE_II_ROWS) - {"bp"}))
def test_every_table_ii_row_is_an_experiment(row, tmp_path):
    name = "nebp_plus" if row == "nebp_plus" else f"ablation_{row}"
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[f"experiment={name}", f"paths.output_dir={tmp_path}",
                                          f"paths.root_dir={ROOT}"])
    networks = cfg.model.networks
    features = TABLE_II_ROWS[row]["affinity"]
    assert (networks.affinity is None) if features is None else (list(networks.affinity.features) == list(features))
    assert (networks.false_alarm is not None) == TABLE_II_ROWS[row]["false_alarm"], name


def training_module(tmp_path, *overrides, class_params=None):
    """The NebpPlusModule train.py builds for experiment=nebp_plus and the overrides (no data read)."""
    import hydra

    from nebp_lightning.cli import to_plain

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=nebp_plus", f"paths.output_dir={tmp_path}",
                                          f"paths.root_dir={ROOT}", *overrides])
    return hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker), class_params=class_params or {},
                                   bev_available=True)


def save_checkpoint(module, path: Path) -> Path:
    """`module` saved as train.py's checkpoints hold it (weights, hyper-parameters, epoch, Lightning version)."""
    import lightning
    import torch

    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "epoch": 0,
                "pytorch-lightning_version": lightning.__version__}, path)
    return path


@pytest.mark.parametrize("scheduler", ["cosine", "step"])
def test_optimizer_and_scheduler_come_from_the_config(scheduler, tmp_path):
    module = training_module(tmp_path, f"model/scheduler={scheduler}", "model.optimizer.lr=0.005")
    configured = module.configure_optimizers()
    assert configured["optimizer"].param_groups[0]["lr"] == 0.005
    expected = {"cosine": "CosineAnnealingLR", "step": "StepLR"}[scheduler]
    assert type(configured["lr_scheduler"]["scheduler"]).__name__ == expected


def test_only_validation_keeps_bev_patches_across_calls(tmp_path):
    """Validation sees the same samples every epoch and caches their patches; a single pass (eval.py, the
    held-out report) would only fill the cache, so its hooks render without one."""
    module = training_module(tmp_path)
    assert module.enhancer_factory(module.make_tracker()).patch_cache is None
    assert module.enhancer_factory(module.make_tracker(), cache_patches=True).patch_cache is module.patch_cache


@pytest.mark.parametrize("config,experiment", [("eval", "bp"), ("train", "nebp_plus"),
                                               ("train", "ablation_affinity_motion_bp")])
def test_command_line_tracker_choice_wins_over_the_experiment(config, experiment, tmp_path):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config, overrides=[f"experiment={experiment}", "tracker=gaussian",
                                         f"paths.output_dir={tmp_path}", f"paths.root_dir={ROOT}"])
    assert cfg.tracker.backend == "gaussian"


def test_the_training_module_tracks_with_the_configured_backend(tmp_path):
    import hydra

    from nebp_lightning.bp.gaussian import GaussianMultiClassTracker
    from nebp_lightning.cli import to_plain

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=nebp_plus", "tracker=gaussian", f"paths.output_dir={tmp_path}",
                                          f"paths.root_dir={ROOT}"])
    module = hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker), class_params={}, bev_available=True)
    assert isinstance(module.tracker, GaussianMultiClassTracker)
    assert isinstance(module.make_tracker(), GaussianMultiClassTracker)


def test_oracle_rows_on_the_test_split_need_no_checkpoint(data_cache, tmp_path):
    """experiment=oracle and its two one-coefficient variants track the held-out split with f_omega / f_rho
    from the annotations; the full oracle is the ceiling of BP there."""
    amota, results = {}, {}
    for experiment in ("bp", "oracle", "oracle_false_alarm", "oracle_affinity"):
        out = tmp_path / experiment
        cfg = compose_eval([f"experiment={experiment}", *SMALL_DATA, "data.split=synth_test", "progress=false",
                            "eval.fast=true"], out)
        assert cfg.task_name == experiment
        amota[experiment] = run_eval(cfg, out)["amota"]
        assert (out / "metrics_summary.json").is_file() and (out / "tracking_results.json").is_file()
        results[experiment] = json.loads((out / "tracking_results.json").read_text())["results"]
    assert amota["oracle"] >= amota["bp"], amota
    # each oracle's coefficients reach the tracker: its submission differs from BP's (on one 8 s scene the
    # AMOTA of some rows may still tie with BP's)
    for experiment in ("oracle", "oracle_false_alarm", "oracle_affinity"):
        assert results[experiment] != results["bp"], experiment


@pytest.mark.parametrize("overrides,message", [
    (["experiment=oracle", "ckpt_path=x.ckpt"], "takes no ckpt_path"),
    (["experiment=oracle", "oracle.false_alarm=false", "oracle.affinity=false"], "both false: that is plain BP"),
    (["experiment=oracle", "oracle.affinity_value=0"], "oracle.affinity_value must be positive"),
])
def test_bad_oracle_configs_name_the_field(overrides, message, data_cache, tmp_path):
    cfg = compose_eval([*overrides, *SMALL_DATA, "progress=false"], tmp_path)
    with pytest.raises(ValueError, match=message):
        run_eval(cfg, tmp_path)


def test_oracle_coefficients_from_the_identities():
    import torch

    from nebp_lightning.oracle import oracle_coefficients

    po = torch.tensor([5, -1, 7])           # PO 0 carries instance 5, PO 1 none, PO 2 instance 7
    meas = torch.tensor([7, -1, 5, 9])      # measurement 1 is a false alarm, 3 an object without a PO
    gate = torch.ones(3, 4, dtype=torch.bool)
    gate[0, 2] = False                      # PO 0 and its measurement outside the gate: no boost
    f_rho, f_omega = oracle_coefficients(po, meas, gate, affinity_value=50.0)
    assert f_omega.tolist() == [1.0, 0.0, 1.0, 1.0]
    expected = torch.zeros(3, 4)
    expected[2, 0] = 50.0
    assert torch.equal(f_rho, expected.double())
    f_rho, f_omega = oracle_coefficients(po, meas, gate, false_alarm=False)
    assert f_omega.tolist() == [1.0] * 4 and f_rho[2, 0] == 10.0
    f_rho, f_omega = oracle_coefficients(po, meas, gate, affinity=False)
    assert not f_rho.any() and f_omega.tolist() == [1.0, 0.0, 1.0, 1.0]


@pytest.mark.parametrize("auc", [0.9, 0.967])
def test_oracle_of_a_given_auc_is_a_calibrated_likelihood_ratio(auc):
    """oracle.false_alarm_auc: the likelihood ratios rank true detections above false alarms with that ROC AUC
    (Mann-Whitney estimate), and they are likelihood ratios: a Gaussian log LR is one exactly when its mean
    is +- half its variance (+ for objects, - for false alarms; E[LR | false alarm] = 1)."""
    import torch

    from nebp_lightning.errors import ConfigError
    from nebp_lightning.oracle import OracleEnhancer, evidence_likelihood_ratio

    n = 20000
    is_true = (torch.arange(2 * n) < n).double()
    lr = evidence_likelihood_ratio(is_true, auc, torch.Generator().manual_seed(3))
    true, false = lr[:n].log(), lr[n:].log()
    ranks = torch.cat([true, false]).argsort().argsort().double() + 1.0
    mann_whitney = (ranks[:n].sum() - n * (n + 1) / 2) / (n * n)
    assert abs(mann_whitney.item() - auc) < 0.006
    for log_lr, sign in ((true, 1.0), (false, -1.0)):
        assert abs(log_lr.mean().item() - sign * log_lr.var().item() / 2) < 0.1
    again = evidence_likelihood_ratio(is_true, auc, torch.Generator().manual_seed(3))
    assert torch.equal(lr, again)
    for bad in (0.5, 1.0, 1.2, "high"):
        with pytest.raises(ConfigError, match="oracle.false_alarm_auc must be a number in"):
            OracleEnhancer(None, false_alarm_auc=bad)
    with pytest.raises(ConfigError, match="needs oracle.false_alarm=true"):
        OracleEnhancer(None, false_alarm=False, false_alarm_auc=0.9)


@pytest.fixture()
def trained_checkpoint(tmp_path):
    """A checkpoint as train.py writes it, of a model trained with the Gaussian backend, gate_sigma=4 and
    seed 7 (untrained weights: only the settings matter here)."""
    module = training_module(tmp_path, "tracker=gaussian", "tracker.params.gate_sigma=4.0", "seed=7",
                             class_params={"car": {"detection_prob": 0.8}})
    return save_checkpoint(module, tmp_path / "trained.ckpt")


def eval_with_checkpoint(ckpt, overrides, out_dir, caplog):
    """run_eval as `eval.py experiment=nebp_plus ckpt_path=CKPT *overrides` runs it; (tracker, log lines)."""
    import logging

    from nebp_lightning.tasks import checkpoint_settings

    command_line = ["experiment=nebp_plus", f"ckpt_path={ckpt}", *SMALL_DATA, "eval.fast=true", "progress=false",
                    *overrides]
    cfg = compose_eval(command_line, out_dir)
    trackers = []
    make = checkpoint_settings.make_tracker  # the checkpoint's tracker (tasks/checkpoint_settings.py)

    def spy(*args, **kwargs):
        trackers.append(make(*args, **kwargs))
        return trackers[-1]

    caplog.clear()
    with caplog.at_level(logging.INFO, logger="nebp_lightning.cli"), pytest.MonkeyPatch.context() as patch:
        patch.setattr(checkpoint_settings, "make_tracker", spy)
        run_eval(cfg, out_dir, command_line)
    assert (out_dir / "metrics_summary.json").is_file()
    return trackers[-1], [r.getMessage() for r in caplog.records if r.name == "nebp_lightning.cli"]


def test_checkpoint_settings_are_kept_unless_the_command_line_sets_them(trained_checkpoint, data_cache,
                                                                         tmp_path, caplog):
    from nebp_lightning.bp.gaussian import GaussianMultiClassTracker

    tracker, lines = eval_with_checkpoint(trained_checkpoint, [], tmp_path / "kept", caplog)
    assert isinstance(tracker, GaussianMultiClassTracker) and tracker.seed == 7
    assert tracker.params["car"].gate_sigma == 4.0 and tracker.params["car"].detection_prob == 0.8
    assert "tracker.backend=gaussian from the checkpoint" in lines
    assert "seed=7 from the checkpoint" in lines
    assert "BP parameters and input stage from the checkpoint (estimated on its training split)" in lines
    # what .hydra/config.yaml cannot show (its seed is the config's 0), and the seed of its row
    settings = json.loads((tmp_path / "kept" / "checkpoint_settings.json").read_text())
    assert settings["seed"] == 7 and settings["checkpoint"] == str(trained_checkpoint)
    assert settings["tracker"]["params"]["gate_sigma"] == 4.0 and settings["from_command_line"] == []
    hydra_dir = tmp_path / "kept" / ".hydra"  # as Hydra writes it for this command line: the config's seed 0
    hydra_dir.mkdir()
    (hydra_dir / "config.yaml").write_text(json.dumps({"task_name": "nebp_plus", "seed": 0,
                                                       "data": {"split": "synth_val", "test_split": "synth_test"}}))
    (hydra_dir / "overrides.yaml").write_text(json.dumps(["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}"]))
    assert load_script().load_run(tmp_path / "kept", "val").seed == 7

    tracker, lines = eval_with_checkpoint(trained_checkpoint, ["tracker=particle", "tracker.params.num_particles=300",
                                                               "tracker.params.prune_threshold=0.001", "seed=3"],
                                          tmp_path / "overridden", caplog)
    assert not isinstance(tracker, GaussianMultiClassTracker) and tracker.seed == 3
    car = tracker.params["car"]
    assert (car.num_particles, car.prune_threshold) == (300, 0.001)   # the command line's
    assert (car.gate_sigma, car.detection_prob) == (4.0, 0.8)         # still the checkpoint's
    for line in ("tracker.backend=particle from the command line", "tracker.params.num_particles=300 from the "
                 "command line", "tracker.params.prune_threshold=0.001 from the command line",
                 "seed=3 from the command line"):
        assert line in lines, (line, lines)
    settings = json.loads((tmp_path / "overridden" / "checkpoint_settings.json").read_text())
    assert settings["seed"] == 3 and settings["tracker"]["params"]["num_particles"] == 300
    assert {"seed", "tracker.backend", "tracker.params.num_particles", "tracker.params.prune_threshold"} \
        <= set(settings["from_command_line"]) and "tracker.params.gate_sigma" not in settings["from_command_line"]


def test_the_command_line_train_split_re_estimates_the_checkpoint_parameters(trained_checkpoint, data_cache,
                                                                             tmp_path, caplog):
    out = tmp_path / "estimated"
    tracker, lines = eval_with_checkpoint(trained_checkpoint, ["data.train_split=synth_train"], out, caplog)
    assert "BP parameters and input stage from the command line (data.train_split): estimated on split " \
           "'synth_train'" in lines
    assert (out / "class_params.yaml").is_file()
    assert tracker.params["car"].detection_prob != 0.8  # the estimate replaced the checkpoint's value


def test_an_estimate_setting_equal_to_the_checkpoints_keeps_its_parameters(trained_checkpoint, data_cache,
                                                                           tmp_path, caplog):
    same = tmp_path / "same"
    tracker, lines = eval_with_checkpoint(trained_checkpoint, ["tracker.estimate_outliers=false"], same, caplog)
    assert "tracker.estimate_outliers=False as the checkpoint's: no new estimate" in lines
    assert "BP parameters and input stage from the checkpoint (estimated on its training split)" in lines
    assert tracker.params["car"].detection_prob == 0.8 and not (same / "class_params.yaml").exists()
    other = tmp_path / "other"
    tracker, lines = eval_with_checkpoint(trained_checkpoint, ["tracker.estimate_outliers=true"], other, caplog)
    assert "BP parameters and input stage from the command line (tracker.estimate_outliers): estimated on split " \
           "'synth_train'" in lines
    assert tracker.params["car"].detection_prob != 0.8 and (other / "class_params.yaml").is_file()


@pytest.mark.parametrize("override,message", [
    ("model.networks.encoder.statistics=true",
     "model.networks.encoder.statistics: with ckpt_path={ckpt} the model is the checkpoint's"),
    ("model.loss.u=0.1", "model.loss.u: with ckpt_path={ckpt} the model is the checkpoint's"),
    ("model/scheduler=cosine", "model/scheduler: with ckpt_path={ckpt} the model is the checkpoint's"),
    ("data.bev=none", "data.bev=none: the networks of ckpt_path={ckpt} were trained with the shape and heat"),
    ("tracker.params.num_particles=10000", "tracker.params.num_particles=10000: the gaussian backend "
                                           "(tracker=gaussian) does not read it"),  # the checkpoint's backend
])
def test_a_model_setting_cannot_change_for_a_trained_model(override, message, trained_checkpoint, data_cache,
                                                          tmp_path, capsys):
    from nebp_lightning.errors import exit_on_user_error

    command_line = ["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}", *SMALL_DATA, override]
    cfg = compose_eval(command_line, tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        exit_on_user_error(run_eval)(cfg, tmp_path, command_line)
    assert exit_info.value.code == 2
    assert "Error: " + message.format(ckpt=trained_checkpoint) in capsys.readouterr().err
    assert not (tmp_path / "tracking_results.json").exists()


def test_a_checkpoint_refuses_bev_maps_of_another_width(trained_checkpoint, data_cache, tmp_path, capsys):
    """A checkpoint trained on 64/32 maps and a world rendered at 256/10: exit code 2 before tracking, one
    line naming both widths and data.bev, nothing written."""
    from nebp_lightning.errors import exit_on_user_error

    command_line = ["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}", *SMALL_DATA,
                    "data.synthetic.bev_shape_channels=256", "data.synthetic.bev_heat_channels=10", "progress=false"]
    with pytest.raises(SystemExit) as exit_info:
        exit_on_user_error(run_eval)(compose_eval(command_line, tmp_path), tmp_path, command_line)
    assert exit_info.value.code == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "Error" in line]
    assert err == [f"Error: ckpt_path={trained_checkpoint} was trained on BEV maps of 64 shape and 32 heat channels; "
                   "data.bev=synthetic has 256 shape and 10 heat channels: give maps of the checkpoint's widths, or "
                   "train on these"]
    assert not (tmp_path / "tracking_results.json").exists()


def test_heat_class_alignment_needs_a_layout_of_equal_class_groups(tmp_path):
    """model.networks.encoder.heat_class_aligned=true on maps of unknown heat layout (per-sample maps without a
    heat_layout array) or of classes owning unequal channel counts: a ConfigError naming the layout."""
    import hydra

    from nebp_lightning.cli import to_plain
    from nebp_lightning.errors import ConfigError, user_error_in

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=nebp_plus", "model.networks.encoder.heat_class_aligned=true",
                                          f"paths.output_dir={tmp_path}", f"paths.root_dir={ROOT}"])
    build = lambda **widths: hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker),  # noqa: E731
                                                     class_params={}, bev_available=True, **widths)
    for widths, message in [({"heat_channels": 10, "heat_layout": None},
                             r"heat_class_aligned=true needs .* the BEV heat layout is None$"),
                            ({"heat_channels": 3, "heat_layout": ["car", "car", "bus"]},
                             r"the BEV heat layout is \('car', 'car', 'bus'\)$")]:
        with pytest.raises(Exception) as error:  # Hydra's instantiate wraps it; the CLI finds it (user_error_in)
            build(**widths)
        assert isinstance(user_error_in(error.value), ConfigError)
        assert re.search(message, str(user_error_in(error.value)))
    module = build(shape_channels=16, heat_channels=8, heat_layout=["bicycle", "bus", "car", "motorcycle",
                                                                    "pedestrian", "trailer", "truck", "objectness"])
    assert module.networks.encoder.heat.in_channels == 8 and module.networks.encoder.shape.in_channels == 16


def hparams_table(directory):
    """What TensorBoard's HPARAMS tab shows of the run logged in `directory`: (column names in the order the
    tab lists them, this run's values, metric columns, scalar tags)."""
    from tensorboard.backend.event_processing import event_file_loader
    from tensorboard.plugins.hparams import backend_context, plugin_data_pb2

    experiment, values, tags = None, {}, set()
    for path in directory.glob("events.out.tfevents.*"):
        for event in event_file_loader.LegacyEventFileLoader(str(path)).Load():
            for value in event.summary.value:
                tags.add(value.tag)
                if value.metadata.plugin_data.plugin_name != "hparams":
                    continue
                data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
                if data.HasField("experiment"):
                    experiment = data.experiment
                if data.HasField("session_start_info"):
                    values = {k: v.WhichOneof("kind") and getattr(v, v.WhichOneof("kind"))
                              for k, v in data.session_start_info.hparams.items()}
    assert experiment is not None, f"no HPARAMS experiment in {directory}"
    backend_context._sort_and_reduce_to_hparams_limit(experiment)  # the order of the tab's columns
    return ([info.name for info in experiment.hparam_infos], values,
            [info.name.tag for info in experiment.metric_infos], tags)


def test_eval_logs_metrics_and_hparams_led_by_the_ablation_axes(data_cache, tmp_path):
    from nebp_lightning.hparams import AXES, LEADING, METRIC_TAGS, run_label

    out = tmp_path / "bp"
    cfg = compose_eval(["experiment=bp", *SMALL_DATA, "data.split=synth_test", "progress=false", "eval.fast=true"],
                       out)
    metrics = run_eval(cfg, out)
    columns, values, metric_columns, tags = hparams_table(out / "tensorboard")
    assert columns[:len(LEADING)] == list(LEADING) and "tracker.params.gate_sigma" in columns
    assert {k: values.get(k) for k in AXES} == {"features": "none", "u": None, "lr": None, "backend": "gaussian",
                                                "particles": None, "seed": 0, "tags": "bp"}
    assert values["task"] == "bp" and metric_columns == list(METRIC_TAGS)
    # the evaluated split is the held-out one: its metrics fill train.py's test/* columns too
    assert {"hp/amota", "test/amota", "test/ids"} <= tags

    out = tmp_path / "particle"
    command_line = ["experiment=bp", *SMALL_DATA, "progress=false", "eval.fast=true", "tracker=particle",
                    "tracker.params.num_particles=100", "seed=2"]
    run_eval(compose_eval(command_line, out), out, command_line)
    columns, values, _, tags = hparams_table(out / "tensorboard")
    assert columns[:len(LEADING)] == list(LEADING)
    assert values["run"] == run_label("bp", command_line)  # the row label of collect_results.py
    assert (values["backend"], values["particles"], values["seed"]) == ("particle", 100, 2)
    assert "hp/amota" in tags and "test/amota" not in tags  # synth_val is not the held-out split
    assert metrics["amota"] > 0


def test_eval_over_processes_gives_the_single_process_submission(trained_checkpoint, data_cache, tmp_path):
    """eval.processes=2 forks workers that track whole scenes; the boxes, gathered in scene order, give the
    same submission as one process: BP and an NEBP+ checkpoint (its networks in the workers), Gaussian
    backend."""
    split = [*SMALL_DATA, "data.split=synth_train", "eval.fast=true", "progress=false"]  # 2 scenes
    runs = {"bp": ["experiment=bp"], "nebp_plus": ["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}"]}
    for name, overrides in runs.items():
        texts, stats = [], []
        for processes in (1, 2):
            out = tmp_path / f"{name}_{processes}"
            command_line = [*overrides, *split, f"eval.processes={processes}"]
            run_eval(compose_eval(command_line, out), out, command_line)
            texts.append((out / "tracking_results.json").read_text())
            stats.append(json.loads((out / "tracking_stats.json").read_text()))
        assert texts[0] == texts[1], name
        assert stats[0]["frames"] == stats[1]["frames"] == 32 and stats[1]["frames_per_second"] > 0


@pytest.mark.parametrize("processes", [0, 1.5, "two"])
def test_eval_processes_must_be_a_positive_integer(processes, tmp_path):
    """Checked before anything is read or written."""
    from nebp_lightning.errors import ConfigError

    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=f"eval.processes must be a positive integer, got {processes!r}"):
        run_eval(compose_eval(["experiment=bp", *SMALL_DATA, "progress=false", f"eval.processes={processes}"],
                              out), out)
    assert not out.exists() or not any(out.iterdir())


def test_eval_scene_batch_gives_the_submission_of_one_scene_at_a_time(data_cache, tmp_path):
    """eval.scene_batch (auto: the Gaussian BP steps its scenes together) submits the boxes of tracking each
    scene alone, up to rounding: the same boxes and identities, the same AMOTA."""
    split = [*SMALL_DATA, "data.split=synth_train", "eval.fast=true", "progress=false"]  # 2 scenes
    results = {}
    for scene_batch in (1, "auto"):
        out = tmp_path / f"batch_{scene_batch}"
        command_line = ["experiment=bp", *split, f"eval.scene_batch={scene_batch}"]
        run_eval(compose_eval(command_line, out), out, command_line)
        results[scene_batch] = (json.loads((out / "tracking_results.json").read_text())["results"],
                                json.loads((out / "metrics_summary.json").read_text())["amota"])
    (one, amota_one), (auto, amota_auto) = results[1], results["auto"]
    assert amota_one == pytest.approx(amota_auto, abs=1e-9) and one.keys() == auto.keys()
    for token in one:
        assert [(b["tracking_id"], b["tracking_name"]) for b in one[token]] == \
            [(b["tracking_id"], b["tracking_name"]) for b in auto[token]]
        for a, b in zip(one[token], auto[token]):
            assert a["translation"] == pytest.approx(b["translation"], abs=1e-6)
    assert sum(len(boxes) for boxes in one.values()) > 100


@pytest.mark.parametrize("scene_batch", [0, 1.5, "all"])
def test_eval_scene_batch_must_be_a_positive_integer_or_auto(scene_batch, trained_checkpoint, tmp_path):
    """Checked before anything is read or written; with a checkpoint only 1 (or auto) is accepted."""
    from nebp_lightning.errors import ConfigError

    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=f"eval.scene_batch must be a positive integer or auto, got {scene_batch!r}"):
        run_eval(compose_eval(["experiment=bp", *SMALL_DATA, "progress=false", f"eval.scene_batch={scene_batch}"],
                              out), out)
    command_line = ["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}", *SMALL_DATA, "progress=false",
                    "eval.scene_batch=4"]
    with pytest.raises(ConfigError, match="eval.scene_batch=4: scenes step together only in BP without networks"):
        run_eval(compose_eval(command_line, out), out, command_line)
    assert not out.exists() or not any(out.iterdir())


def checkpoint_with_affinity_bias(tmp_path, bias: float):
    """An NEBP+ checkpoint whose affinity network outputs f_rho = bias on every gated pair (the last layer's
    weights zero), the other weights those of seed 0."""
    import torch

    torch.manual_seed(0)
    module = training_module(tmp_path, "tracker=gaussian", "seed=0")
    last = module.networks.output_layers()[0]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(bias)
    return save_checkpoint(module, tmp_path / f"affinity_{bias}.ckpt")


def test_eval_without_the_affinity_term_tracks_as_if_f_rho_were_zero(data_cache, tmp_path):
    """eval.affinity=false: relu(f_rho) = 0 in the enhanced messages. A checkpoint with f_rho = +5 on every pair
    tracks otherwise with its affinity network than without, and without it exactly as one with f_rho = -5 (the
    same false-alarm network) tracks with it."""
    split = [*SMALL_DATA, "data.split=synth_train", "eval.fast=true", "progress=false"]
    submissions = {}
    for bias, keep in ((-5.0, True), (5.0, True), (5.0, False)):
        ckpt = checkpoint_with_affinity_bias(tmp_path, bias)
        out = tmp_path / f"run_{bias}_{keep}"
        command_line = ["experiment=nebp_plus", f"ckpt_path={ckpt}", *split, f"eval.affinity={str(keep).lower()}"]
        run_eval(compose_eval(command_line, out), out, command_line)
        submissions[bias, keep] = json.loads((out / "tracking_results.json").read_text())["results"]
    assert submissions[-5.0, True] == submissions[5.0, False]
    assert submissions[5.0, True] != submissions[5.0, False]


@pytest.mark.parametrize("overrides,message", [
    (["experiment=bp", "eval.affinity=false"], "eval.affinity=false removes the affinity term of a trained NEBP"),
    (["experiment=bp", "eval.affinity=maybe"], "eval.affinity='maybe': must be true or false"),
])
def test_bad_affinity_switch_is_refused_before_anything_is_written(overrides, message, tmp_path):
    from nebp_lightning.errors import ConfigError

    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=re.escape(message)):
        run_eval(compose_eval([*overrides, *SMALL_DATA, "progress=false"], out), out)
    assert not out.exists() or not any(out.iterdir())


def unannotated_copy(source_root: Path, split: str, root: Path) -> tuple[Path, set[str]]:
    """A copy of a nuScenes-format data root in which `split` has no annotations, as nuScenes test: every
    sample_annotation record of its samples removed, and the instances left without one. Returns the copy
    and the sample tokens of the split (read from the tables, independently of the loader)."""
    import shutil

    shutil.copytree(source_root, root)
    tables = root / "v1.0-synthetic"
    load = lambda name: json.loads((tables / f"{name}.json").read_text())  # noqa: E731
    scene_names = set(load("splits")[split])
    scenes = {scene["token"] for scene in load("scene") if scene["name"] in scene_names}
    samples = {sample["token"] for sample in load("sample") if sample["scene_token"] in scenes}
    annotations = [a for a in load("sample_annotation") if a["sample_token"] not in samples]
    assert len(annotations) < len(load("sample_annotation"))  # the split had annotations
    kept = {a["instance_token"] for a in annotations}
    (tables / "sample_annotation.json").write_text(json.dumps(annotations))
    (tables / "instance.json").write_text(json.dumps([i for i in load("instance") if i["token"] in kept]))
    return root, samples


@pytest.fixture()
def test_split_root(data_cache, tmp_path):
    """(data=nuscenes overrides of a copied small synthetic root whose synth_test split has no annotations,
    the split's sample tokens)."""
    from nebp_lightning.cli import to_plain
    from nebp_lightning.data.resolve import resolve_data
    from nebp_lightning.data.synthetic import detections_path

    source = resolve_data(to_plain(compose_eval(SMALL_DATA, tmp_path / "compose").data)).dataroot
    root, samples = unannotated_copy(source, "synth_test", tmp_path / "no_test_annotations")
    return ["data=nuscenes", f"data.dataroot={root}", "data.version=v1.0-synthetic", "data.split=synth_test",
            f"data.detections={detections_path(root, 'synth_test')}", "progress=false"], samples


def test_a_split_without_annotations_gets_a_submission_not_evaluated(test_split_root, trained_checkpoint, tmp_path,
                                                                     caplog):
    """eval.evaluate=false tracks a split without annotations (nuScenes test) and writes its submission in the
    official format, every sample token present and the meta of eval.meta, without metrics: an NEBP+
    checkpoint with BEV maps, and BP with its parameters and input stage estimated on the annotated train
    split."""
    import logging

    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.tracking.data_classes import TrackingBox

    from nebp_lightning.data.synthetic import detections_path
    from nebp_lightning.eval.submission import MAX_BOXES_PER_SAMPLE, load_submission

    config_factory("tracking_nips_2019")  # registers the tracking class names the devkit's reader checks against

    data, samples = test_split_root
    root = Path(data[1].split("=", 1)[1])
    meta = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": True, "use_external": False}
    runs = {"nebp_plus": ["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}", "data.bev=synthetic"],
            "bp": ["experiment=bp", "data.train_split=synth_train",
                   f"data.train_detections={detections_path(root, 'synth_train')}"]}
    for name, run in runs.items():
        out = tmp_path / name
        command_line = [*run, *data, "eval.evaluate=false", "eval.meta.use_camera=true", "eval.meta.use_map=true"]
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="nebp_lightning.cli"):
            assert run_eval(compose_eval(command_line, out), out, command_line) == {}
        result = out / "tracking_results.json"
        submission = load_submission(result)  # our reader validates every box
        assert set(submission.results) == samples and submission.meta == meta, name
        assert submission.num_boxes() > 0, name
        predictions, devkit_meta = load_prediction(str(result), MAX_BOXES_PER_SAMPLE, TrackingBox)
        assert set(predictions.sample_tokens) == samples and devkit_meta == meta
        assert not (out / "metrics_summary.json").exists() and (out / "tracking_stats.json").is_file()
        assert (out / "class_params.yaml").is_file() == (name == "bp")  # estimated on the train split
        written = [r.getMessage() for r in caplog.records if "not evaluated" in r.getMessage()]
        assert written == [(f"submission {result} written, not evaluated (eval.evaluate=false): {len(samples)} "
                            f"samples of split 'synth_test', meta {meta}")], name


def test_evaluating_a_split_without_annotations_is_one_line_naming_the_split(test_split_root, trained_checkpoint,
                                                                            tmp_path, capsys):
    """eval.evaluate=true (the default) on a split without annotations: exit code 2 and one line naming the split,
    before anything is tracked or written."""
    from nebp_lightning.errors import exit_on_user_error

    data, _ = test_split_root
    for run in (["experiment=bp"], ["experiment=nebp_plus", f"ckpt_path={trained_checkpoint}"]):
        out = tmp_path / run[0].split("=")[1]
        command_line = [*run, *data]
        with pytest.raises(SystemExit) as exit_info:
            exit_on_user_error(run_eval)(compose_eval(command_line, out), out, command_line)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        (line,) = [line for line in err.splitlines() if line.startswith("Error: ")]
        assert line.startswith("Error: data.split='synth_test' of ") and "has no annotations" in line, line
        assert "eval.evaluate=false" in line
        assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("override,message", [
    ("eval.evaluate=maybe", "eval.evaluate='maybe': must be true or false"),
    ("eval.meta.use_radar=1", "eval.meta.use_radar=1: must be true or false"),
    ("+eval.meta.use_sonar=true", "eval.meta.use_sonar: not a submission meta flag"),
    ("eval.device=tpu", "eval.device='tpu': must be cpu, cuda, cuda:N or auto"),
])
def test_bad_submission_settings_are_refused_before_any_data_is_read(override, message, tmp_path, monkeypatch):
    from nebp_lightning.errors import ConfigError
    from nebp_lightning.tasks import evaluate

    monkeypatch.setattr(evaluate, "resolve_data", lambda *a: pytest.fail("the data was read"))
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=re.escape(message)):
        run_eval(compose_eval(["experiment=bp", override], out), out)
    assert not out.exists() or not any(out.iterdir())
