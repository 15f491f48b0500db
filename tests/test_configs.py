"""The Hydra configs as users compose them: tracker backends from one base, overrides a backend ignores."""

import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import nebp_lightning.commands  # noqa: F401  (registers the resume_run_dir resolver of hydra/train.yaml)
from nebp_lightning.cli import CONFIG_DIR, run_eval, run_train, to_plain
from nebp_lightning.errors import ConfigError
from nebp_lightning.tracking import BACKEND_ONLY_PARAMS

ROOT = Path(__file__).resolve().parents[1]
SMALL_DATA = ["data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1",
              "data.synthetic.num_test_scenes=1", "data.synthetic.scene_seconds=6"]


def composed(name, overrides, tmp_path, hydra=False):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(name, overrides=[f"paths.output_dir={tmp_path}", f"paths.root_dir={ROOT}", *overrides],
                       return_hydra_config=hydra)


def test_both_backends_compose_from_one_base_with_only_their_own_keys(tmp_path):
    gaussian = to_plain(composed("eval", ["experiment=bp", "tracker=gaussian"], tmp_path).tracker)
    particle = to_plain(composed("eval", ["experiment=bp", "tracker=particle"], tmp_path).tracker)
    assert (gaussian.pop("backend"), particle.pop("backend")) == ("gaussian", "particle")
    own = BACKEND_ONLY_PARAMS["particle"]
    assert {name: particle["params"].pop(name) for name in own} == {"num_particles": 1000, "rejuvenation_ess": 0.1,
                                                                      "lazy_births": True}
    assert {name: gaussian["params"].pop(name) for name in own} == {"num_particles": None, "rejuvenation_ess": None,
                                                                      "lazy_births": None}
    assert gaussian == particle  # every other key is the base's
    # the two files hold nothing of the base: a shared default is changed in one place
    gaussian_file = OmegaConf.load(CONFIG_DIR / "tracker" / "gaussian.yaml")
    particle_file = OmegaConf.load(CONFIG_DIR / "tracker" / "particle.yaml")
    assert set(gaussian_file) == {"defaults", "backend"}
    assert set(particle_file) == {"defaults", "backend", "params"} and set(particle_file.params) == set(own)


@pytest.mark.parametrize("override", ["tracker.params.num_particles=10000", "tracker.params.rejuvenation_ess=0.2",
                                      "+tracker.classes.car.num_particles=500", "tracker.scale.num_particles=2"])
@pytest.mark.parametrize("config", ["eval", "train"])
def test_an_override_the_gaussian_backend_ignores_is_an_error_naming_it(config, override, tmp_path):
    experiment = "experiment=bp" if config == "eval" else "experiment=nebp_plus"
    cfg = composed(config, [experiment, override, *SMALL_DATA], tmp_path)
    key = override.lstrip("+").split("=")[0]
    with pytest.raises(ConfigError, match=rf"{key}=.*the gaussian backend \(tracker=gaussian\) does not read it, "
                                          rf"it is a setting of tracker=particle"):
        (run_eval if config == "eval" else run_train)(cfg, tmp_path)
    assert not list(tmp_path.iterdir())  # refused before anything is written


def test_the_particle_backend_takes_its_own_keys(tmp_path):
    from nebp_lightning.cli import configured_tracker

    cfg = composed("eval", ["experiment=bp", "tracker=particle", "tracker.params.num_particles=300",
                            "+tracker.classes.car.rejuvenation_ess=0.2"], tmp_path)
    tracker = configured_tracker(to_plain(cfg.tracker), {}, 0)
    assert tracker.params["bus"].num_particles == 300 and tracker.params["car"].rejuvenation_ess == 0.2


def test_a_scale_factor_is_set_without_a_plus_and_the_others_stay_one(tmp_path):
    from nebp_lightning.bp.params import scalable_fields
    from nebp_lightning.cli import configured_params

    base = to_plain(composed("eval", ["experiment=bp"], tmp_path).tracker)
    assert set(base["scale"]) == scalable_fields()  # a new ClassParams field is listed, so it needs no `+` either
    cfg = composed("eval", ["experiment=bp", "tracker.scale.meas_std_pos=1.5", "tracker.scale.survival_prob=2"],
                   tmp_path)
    estimated = {"car": {"meas_std_pos": 0.4, "survival_prob": 0.99, "birth_mean": 0.2}}
    plain, scaled = configured_params(base, estimated)["car"], configured_params(to_plain(cfg.tracker), estimated)["car"]
    assert scaled.meas_std_pos == pytest.approx(0.6) and scaled.survival_prob == pytest.approx(0.98)
    assert scaled.replace(meas_std_pos=plain.meas_std_pos, survival_prob=plain.survival_prob) == plain


@pytest.mark.parametrize("config,overrides", [
    ("eval", ["experiment=bp", "hparams_search=bp_optuna"]),
    ("eval", ["experiment=bp", "hparams_search=bp_optuna", "tracker=particle"]),
    ("train", ["hparams_search=nebp_optuna"]),
    ("train", ["hparams_search=loss_u", "experiment=nebp_plus", "tracker=particle"]),
])
def test_sweeps_compose_over_either_backend(config, overrides, tmp_path):
    cfg = composed(config, overrides, tmp_path, hydra=True)
    missing = object()
    searched = list(cfg.hydra.sweeper.params)
    assert searched and [k for k in searched if OmegaConf.select(cfg, k, default=missing) is missing] == []
    assert cfg.tracker.backend == ("particle" if "tracker=particle" in overrides else "gaussian")


@pytest.mark.parametrize("config", ["eval", "train"])
def test_user_conf_of_the_working_directory_sets_this_machines_defaults(config, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert composed(config, [], tmp_path).torch_threads == 1  # no user_conf/local: nothing changes
    (tmp_path / "user_conf" / "local").mkdir(parents=True)
    (tmp_path / "user_conf" / "local" / "default.yaml").write_text("# @package _global_\ntorch_threads: 3\n")
    assert composed(config, [], tmp_path).torch_threads == 3
    assert composed(config, ["torch_threads=2"], tmp_path).torch_threads == 2  # the command line still wins
    # a config of one's own in the working directory's user_conf/, extending the package's
    (tmp_path / "user_conf" / "data").mkdir()
    (tmp_path / "user_conf" / "data" / "mine.yaml").write_text(
        "defaults:\n  - nuscenes\n  - _self_\nversion: v1.0-mini\n")
    data = composed(config, ["data=mine", "data.dataroot=/d"], tmp_path).data
    assert (data.kind, data.version, data.dataroot) == ("nuscenes", "v1.0-mini", "/d")
    # a conf/ of the working directory is not read: that name is the package's configs (the repository's conf/)
    (tmp_path / "conf" / "local").mkdir(parents=True)
    (tmp_path / "conf" / "local" / "default.yaml").write_text("# @package _global_\ntorch_threads: 4\n")
    assert composed(config, [], tmp_path).torch_threads == 3


def test_nuscenes_dataroot_from_the_environment(tmp_path, monkeypatch):
    from nebp_lightning.data.resolve import resolve_data

    monkeypatch.delenv("NUSCENES_DATAROOT", raising=False)
    data = to_plain(composed("eval", ["experiment=bp", "data=nuscenes"], tmp_path).data)
    with pytest.raises(ConfigError, match="data=nuscenes needs data.version, data.split, data.dataroot, "
                                          "data.detections .*NUSCENES_DATAROOT"):
        resolve_data(data)
    monkeypatch.setenv("NUSCENES_DATAROOT", str(tmp_path / "nuscenes"))
    assert to_plain(composed("eval", ["data=nuscenes"], tmp_path).data)["dataroot"] == str(tmp_path / "nuscenes")
    cfg = composed("eval", ["data=nuscenes", "data.dataroot=/elsewhere"], tmp_path)
    assert to_plain(cfg.data)["dataroot"] == "/elsewhere"  # the command line wins


def callbacks_of(cfg):
    from nebp_lightning.cli import _instantiate_group

    return {type(c).__name__ + (f"({c.monitor})" if hasattr(c, "monitor") else "") for c in _instantiate_group(cfg.callbacks)}


def test_one_file_per_callback_composed_by_default(tmp_path):
    default = {"ModelCheckpoint(val/amota)", "ModelCheckpoint(None)", "LearningRateMonitor", "ModelSummary",
               "ProgressBar"}
    assert callbacks_of(composed("train", ["experiment=nebp_plus"], tmp_path)) == default
    cfg = composed("train", ["experiment=nebp_plus", "callbacks=[default,early_stopping,rich_progress_bar]"], tmp_path)
    assert callbacks_of(cfg) == default - {"ProgressBar"} | {"EarlyStopping(val/amota)", "RichProgressBar"}
    assert cfg.callbacks.early_stopping.mode == "max"
    cfg = composed("train", ["experiment=nebp_plus", "callbacks.learning_rate_monitor=null"], tmp_path)
    assert callbacks_of(cfg) == default - {"LearningRateMonitor"}


@pytest.mark.parametrize("debug", ["fdr", "limit", "overfit", "profiler"])
def test_debug_runs_keep_the_experiment_apart_from_the_real_runs_with_their_own_logger(debug, tmp_path):
    cfg = composed("train", ["experiment=nebp_plus", f"debug={debug}"], tmp_path, hydra=True)
    assert cfg.task_name == "nebp_plus" and list(cfg.logger) == ["csv"]
    run_dir = OmegaConf.select(cfg, "hydra.run.dir")
    assert run_dir.startswith("outputs/debug/nebp_plus/runs/") and run_dir.endswith(f"_debug@{debug}")
    assert OmegaConf.select(cfg, "hydra.sweep.dir").startswith("outputs/debug/multiruns/")  # not beside the real runs
    cfg = composed("train", ["experiment=nebp_plus", f"debug={debug}", "task_name=mine", "logger=tensorboard"],
                   tmp_path)
    assert cfg.task_name == "mine" and list(cfg.logger) == ["tensorboard"]  # the command line wins


def test_run_and_sweep_directories_are_named_by_their_overrides(tmp_path):
    overrides = ["experiment=ablation_false_alarm_only", "model.loss.u=0.1", "tracker=particle", "seed=1",
                 f"data.detections={tmp_path}/d.json", "progress=false"]
    cfg = composed("train", overrides, tmp_path, hydra=True)
    run_dir = OmegaConf.select(cfg, "hydra.run.dir")
    # experiment (the task names it), the paths and progress are left out of the name
    assert run_dir.startswith("outputs/ablation_false_alarm_only/runs/")
    assert run_dir.endswith("_model.loss.u@0.1+seed@1+tracker@particle"), run_dir
    OmegaConf.update(cfg, "hydra.job.num", 3)
    assert cfg.hydra.sweep.subdir == "3_ablation_false_alarm_only_model.loss.u@0.1+seed@1+tracker@particle"
    # one sweep root whatever the task: -m 'experiment=glob(ablation_*)' gathers its jobs in one directory
    other = composed("train", ["experiment=nebp_plus"], tmp_path, hydra=True)
    for sweep_dir in (cfg.hydra.sweep.dir, other.hydra.sweep.dir):
        assert sweep_dir.startswith("outputs/multiruns/") and sweep_dir.count("/") == 2
    plain = composed("eval", ["experiment=bp"], tmp_path, hydra=True)
    assert re.fullmatch(r"outputs/bp/runs/\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d", OmegaConf.select(plain, "hydra.run.dir"))


def test_long_override_names_are_cut_uniquely_and_label_the_row():
    from nebp_lightning.hparams import MAX_NAME, run_label, short_name

    a, b = ",".join(f"data.synthetic.key{i}=1" for i in range(20)), ",".join(f"data.synthetic.key{i}=2" for i in range(20))
    assert len(short_name(a)) == MAX_NAME and short_name(a) != short_name(b)
    assert short_name("model/scheduler=cosine") == "model-scheduler=cosine"
    assert run_label("nebp_plus", ["experiment=nebp_plus", "seed=2", "tracker=particle", "model.loss.u=0.1",
                                   "data.split=synth_test", "hydra.run.dir=x"]) == "nebp_plus model.loss.u=0.1,tracker=particle"
    assert run_label("bp", ["experiment=bp", "seed=0"]) == "bp"


def test_a_sweep_job_and_a_single_run_of_the_same_overrides_share_a_label():
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from nebp_lightning.hparams import run_label

    typed = ["experiment=bp", "eval.fast=true", "tracker.estimate_outliers=false"]
    parsed = OverridesParser.create().parse_overrides([*typed, "seed=0,1"])
    jobs = BasicSweeper.split_arguments(parsed, None)[0]
    assert "eval.fast=True" in jobs[0]  # what the sweeper hands a job of `-m`
    assert {run_label("bp", job) for job in jobs} == {run_label("bp", typed)} \
        == {"bp eval.fast=true,tracker.estimate_outliers=false"}


def test_features_label_names_the_false_alarm_inputs_and_form(tmp_path):
    from nebp_lightning.hparams import features_label

    def networks(*overrides, experiment="nebp_plus"):
        return to_plain(composed("train", [f"experiment={experiment}", *overrides], tmp_path).model.networks)

    off = "model.networks.affinity=null"
    assert features_label(networks()) == "affinity[motion,box,shape,heat,bp]+false_alarm"
    assert features_label(networks(off)) == "false_alarm"
    assert features_label(networks(off, "model.networks.false_alarm.inputs=[box,shape,heat,class]",
                                   "model.networks.false_alarm.form=likelihood_ratio")) \
        == "false_alarm[class,likelihood_ratio]"
    assert features_label(networks(off, "model.networks.false_alarm.inputs=[box,shape,heat,score,class]",
                                   "model.networks.encoder.statistics=true")) \
        == "false_alarm[score,class]+encoder_statistics"
    assert features_label(networks(off, "model.networks.false_alarm=null", "model/networks/clutter=intensity")) \
        == "clutter"
    assert features_label(networks(off, "model/networks/clutter=intensity")) == "false_alarm+clutter"
    assert features_label(networks(off, "model/networks/clutter=intensity", "model.networks.clutter.cross=true")) \
        == "false_alarm+clutter[cross]"
    assert features_label(networks(experiment="ablation_affinity_motion_bp")) == "affinity[motion,bp]"
    assert features_label(networks(experiment="ablation_affinity_shape_bp")) \
        == "affinity[shape,heat,bp]+encoder_statistics+heat_class_aligned"
    assert features_label(networks(off, "model.networks.encoder.statistics=true"), bev_available=False) \
        == "false_alarm"
    assert features_label(networks(off, "model.networks.encoder.heat_class_aligned=true")) \
        == "false_alarm+heat_class_aligned"
    assert features_label(networks(off, "model.networks.encoder.heat_class_aligned=true"), bev_available=False) \
        == "false_alarm"
    assert features_label(networks(experiment="nebp")) == "affinity[motion,shape,bp]+false_alarm[score,class]"
    assert features_label(None, {"false_alarm": True, "affinity": True}) == "oracle[false_alarm,affinity]"
    assert features_label(None, {"false_alarm": True, "affinity": False, "false_alarm_auc": 0.95}) \
        == "oracle[false_alarm_auc=0.95]"


def test_train_without_a_logger_drops_the_learning_rate_monitor(tmp_path):
    """train.py logger=none: Lightning's LearningRateMonitor refuses a trainer without a logger at fit time, so
    train_callbacks leaves it out then (and keeps it, and every other callback, with a logger)."""
    from lightning.pytorch.callbacks import LearningRateMonitor

    from nebp_lightning.cli import train_callbacks

    cfg = composed("train", ["experiment=nebp_plus", "logger=none"], tmp_path)
    with_logger, without = train_callbacks(cfg, True), train_callbacks(cfg, False)
    assert any(isinstance(c, LearningRateMonitor) for c in with_logger)
    assert [type(c) for c in without] == [type(c) for c in with_logger if not isinstance(c, LearningRateMonitor)]


@pytest.mark.parametrize("config", ["train", "eval"])
def test_logger_none_composes_to_no_logger(config, tmp_path):
    from nebp_lightning.cli import _instantiate_group

    assert list(composed(config, ["experiment=bp" if config == "eval" else "experiment=nebp_plus"], tmp_path).logger)
    cfg = composed(config, ["experiment=bp" if config == "eval" else "experiment=nebp_plus", "logger=none"], tmp_path)
    assert not cfg.logger and _instantiate_group(cfg.get("logger")) == []


@pytest.mark.parametrize("overrides,name", [
    (["model.loss.u=-0.5", "seed=1"], "model.loss.u@-0.5+seed@1"),
    (["data.version=v1.0-mini", "model/scheduler=cosine"], "data.version@v1.0-mini+model-scheduler@cosine"),
    (["tags=[a,b]", "++trainer.gradient_clip_val=1.0"], "++trainer.gradient_clip_val@1.0+tags@a-b"),
    (["~callbacks.learning_rate_monitor", "model.loss.u=1e+3"], "model.loss.u@1e+3+-callbacks.learning_rate_monitor"),
])
def test_a_path_into_a_run_directory_is_a_plain_hydra_value_and_shell_word(overrides, name, tmp_path):
    """Run directories are named key@value+key@value: no `=` nor `,` (Hydra's override grammar reads them only
    in a quoted value), no character a shell expands or a file system refuses; ckpt_path into one as typed."""
    import shlex

    from hydra.core.override_parser.overrides_parser import OverridesParser

    from nebp_lightning.preflight import command_line_problem

    cfg = composed("train", ["experiment=nebp_plus", *overrides], tmp_path, hydra=True)
    OmegaConf.update(cfg, "hydra.job.num", 0)
    assert cfg.hydra.sweep.subdir == f"0_nebp_plus_{name}"
    ckpt = f"{tmp_path}/multiruns/2026-12-16_10-40-00/{cfg.hydra.sweep.subdir}/checkpoints/last.ckpt"
    assert not set(ckpt) & set("=,:\\*?\"'<>|[]{}()~$ ") and shlex.quote(ckpt) == ckpt
    (parsed,) = OverridesParser.create().parse_overrides([f"ckpt_path={ckpt}"])
    assert parsed.value() == ckpt
    assert command_line_problem("eval", ["experiment=nebp_plus", f"ckpt_path={ckpt}"]) is None


def test_a_path_holding_equals_signs_is_one_error_line_saying_how_to_quote_it(tmp_path, capsys):
    from nebp_lightning.preflight import check_command_line

    old = f"{tmp_path}/multiruns/T/0_nebp_plus_model.loss.u=0.5,seed=1/checkpoints/last.ckpt"
    with pytest.raises(SystemExit) as exit_info:
        check_command_line("eval", ["experiment=nebp_plus", f"ckpt_path={old}"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (f"Error: ckpt_path={old}: Hydra reads = and , in a path only inside quotes, "
                                       f"and the shell takes off the outer ones: type \"ckpt_path='{old}'\"\n")
    from nebp_lightning.preflight import command_line_problem

    assert command_line_problem("eval", ["experiment=nebp_plus", f"ckpt_path='{old}'"]) is None  # as it says


def test_the_crowded_world_differs_from_the_default_in_its_four_detector_and_density_fields(tmp_path):
    from dataclasses import asdict

    from nebp_lightning.data.synthetic.config import SyntheticConfig

    worlds = {name: SyntheticConfig.from_dict(to_plain(composed("eval", [f"data={name}"], tmp_path).data.synthetic))
              for name in ("synthetic", "synthetic_crowded")}
    default, crowded = asdict(worlds["synthetic"]), asdict(worlds["synthetic_crowded"])
    changed = {k: (default[k], crowded[k]) for k in default if default[k] != crowded[k]}
    assert changed == {"objects_per_scene": (32.0, 96), "pos_noise_std_near": (0.12, 0.35),
                       "pos_noise_std_per_m": (0.006, 0.01), "outlier_prob": (0.08, 0.15)}
    assert worlds["synthetic"].short_hash() != worlds["synthetic_crowded"].short_hash()


def test_the_held_out_world_keeps_the_test_scenes_of_split_streams_and_grows_train_and_val(tmp_path):
    """data=synthetic_heldout: the default world's fields but the split sizes, from per-split streams, so its 256
    test scenes are those of any other train and val sizes with split_streams."""
    from dataclasses import asdict

    from nebp_lightning.data.synthetic import TEST_SPLIT, scene_plan
    from nebp_lightning.data.synthetic.config import SyntheticConfig

    worlds = {name: SyntheticConfig.from_dict(to_plain(composed("train", [f"data={name}"], tmp_path).data.synthetic))
              for name in ("synthetic", "synthetic_heldout")}
    default, heldout = asdict(worlds["synthetic"]), asdict(worlds["synthetic_heldout"])
    changed = {k: (default[k], heldout[k]) for k in default if default[k] != heldout[k]}
    assert changed == {"split_streams": (False, True), "num_train_scenes": (16, 64), "num_val_scenes": (4, 16),
                       "num_test_scenes": (8, 256)}
    small = SyntheticConfig.from_dict({**heldout, "num_train_scenes": 16, "num_val_scenes": 4})
    test_of = lambda cfg: [(i, s) for i, split, s in scene_plan(cfg) if split == TEST_SPLIT]  # noqa: E731
    assert test_of(small) == test_of(worlds["synthetic_heldout"]) and len(test_of(small)) == 256


def _leaves(tree, prefix=""):
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _leaves(sub, f"{prefix}{key}.").items()}
    return {prefix[:-1]: tree}


@pytest.mark.parametrize("data", ["synthetic", "nuscenes"])
def test_the_no_bev_recipe_is_the_papers_recipe_with_its_four_switches_on_any_data(data, tmp_path):
    """experiment=nebp_plus_nobev differs from experiment=nebp_plus in the BEV maps (none, also over data=nuscenes),
    the estimated mixture noise and the clutter network with the cross-class proximity, and nothing else."""
    leaves = {name: _leaves(to_plain(composed("train", [f"data={data}", f"experiment={name}"], tmp_path)))
              for name in ("nebp_plus", "nebp_plus_nobev")}
    changed = {k: (leaves["nebp_plus"].get(k), v) for k, v in leaves["nebp_plus_nobev"].items()
               if leaves["nebp_plus"].get(k) != v}
    clutter = {f"model.networks.clutter.{key}": (None, value) for key, value in (
        ("_target_", "nebp_lightning.nn.clutter.ClutterNetwork"), ("_partial_", True), ("hidden", [32, 32]),
        ("cross", True), ("lr", 0.01))}
    expected = {"task_name": ("nebp_plus", "nebp_plus_nobev"), "tags": (["nebp_plus"], ["nebp_plus", "nobev"]),
                "tracker.estimate_outliers": (False, True), **clutter}
    assert leaves["nebp_plus"]["model.networks.clutter"] is None
    if leaves["nebp_plus"]["data.bev"] != "none":  # data=nuscenes has no BEV maps unless given
        expected["data.bev"] = (leaves["nebp_plus"]["data.bev"], "none")
    assert changed == expected and leaves["nebp_plus_nobev"]["data.bev"] == "none"
