"""A bad value or an unknown key on the command line: one `Error:` line naming the key, the value and what is
allowed (the closest known key for a typo), exit code 2, before any data is read or a file written. The
cases run through the entry points in this process (`commands.train()` / `commands.evaluate()` with the
command line in sys.argv); two run as the scripts users start."""

import os
import re
import subprocess
import sys
from pathlib import Path

from collections.abc import Callable

import pytest
from hydra import compose, initialize_config_dir

from nebp_lightning import commands
from nebp_lightning.cli import CONFIG_DIR
from nebp_lightning.errors import ConfigError
from nebp_lightning.schema import check_config

ROOT = Path(__file__).resolve().parents[1]

BAD = [  # (command, arguments, what the one line must say)
    ("train", ["trainer.max_epochs=ten"], r"^trainer\.max_epochs=ten: expected an integer or null that is at least -1"),
    ("train", ["model.optimizer.lr=fast"], r"^model\.optimizer\.lr=fast: expected a number that is positive$"),
    ("train", ["data.synthetic.num_val_scenes=abc"], r"^data\.synthetic\.num_val_scenes=abc: expected an integer$"),
    ("train", ["trainer.max_epochs=abc", "debug=fdr"], r"^trainer\.max_epochs=abc: expected an integer"),
    ("train", ["trainer.max_epoch=3"], r"^trainer\.max_epoch=3: unknown key; did you mean trainer\.max_epochs\?$"),
    ("train", ["model.loss.u=3"], r"^model\.loss\.u=3: must be in \[0, 1\]$"),
    ("train", ["model.networks.affinity.featurs=[motion,bp]"],
     r"^model\.networks\.affinity\.featurs='\[motion,bp\]': unknown key; "
     r"did you mean model\.networks\.affinity\.features\?$"),
    ("train", ["model.lr=0.1"], r"^model\.lr=0\.1: unknown key of model; did you mean model\.optimizer\.lr\?$"),
    ("train", ["data.synthetic.scene_seconds=-1"], r"^data\.synthetic\.scene_seconds=-1: must be positive$"),
    ("train", ["data=nuscene"],
     r"^data=nuscene: no such option of data; did you mean data=nuscenes\? \(data: nuscenes, "),
    ("train", ["model.networks._target_=gnn"], r"^model\.networks\._target_=gnn: no such class"),
    ("train", ["model.networks.false_alarm.inputs=[box,shape,heet]"],
     r"^model\.networks\.false_alarm\.inputs=\[box,shape,heet\]: heet is not one of box, shape, heat, score, class; "
     r"did you mean heat\?$"),
    ("train", ["model.networks.clutter.cross=true"],
     r"^model\.networks\.clutter\.cross=true: model\.networks\.clutter is null in the composed config \(off\), so it "
     r"has no cross; switch it on with model/networks/clutter=intensity$"),
    ("train", ["model=nebp", "model.networks.gnn.passes=three"],
     r"^model\.networks\.gnn\.passes=three: expected an integer$"),
    ("train", ["+model.networks.u=0.3"], r"^model\.networks\.u=0\.3: unknown key"),
    ("train", ["+callbacks.model_checkpoint.moniter=val/amota"],
     (r"^callbacks\.model_checkpoint\.moniter=val/amota: unknown key; "
      r"did you mean callbacks\.model_checkpoint\.monitor\?$")),
    ("train", ["trainer.devices=two"], r"^trainer\.devices=two: expected a count"),
    ("train", ["data.synthetic.pos_noise_std_near=0.3"],
     (r"^data\.synthetic\.pos_noise_std_near=0\.3: pos_noise_std_near is a setting of SyntheticConfig that the "
      r"composed config does not list: add it with a leading \+: \+data\.synthetic\.pos_noise_std_near=0\.3$")),
    ("train", ["+paths.out_dir=x"], r"^paths\.out_dir=x: unknown key; did you mean paths\.output_dir\?$"),
    ("train", ["seed=-1"], r"^seed=-1: must be non-negative$"),
    ("train", ["data.split=2024"],
     r"^data\.split=2024: expected a string or null \(a string is quoted: data\.split='2024'\)$"),
    ("eval", ["tracker.params.detection_prob=2"], r"^tracker\.params\.detection_prob=2: must lie in \(0, 1\]$"),
    ("eval", ["tracker.backend=kalman"], r"^tracker\.backend=kalman: expected one of particle, gaussian$"),
    ("eval", ["+tracker.classes.cars.detection_prob=0.5"],
     r"^tracker\.classes\.cars: unknown key; did you mean tracker\.classes\.car\?$"),
    ("eval", ["+tracker.classes.car.prune_threshold=0.7"],
     r"^tracker\.classes\.car\.prune_threshold=0\.7: must not exceed declare_threshold \(0\.5\)$"),
    ("eval", ["tracker.params.num_particles=10"],
     r"^tracker\.params\.num_particles=10: the gaussian backend \(tracker=gaussian\) does not read it"),
    ("eval", ["tracker.scale.meas_std_pos=-1"], r"^tracker\.scale\.meas_std_pos=-1: must be positive$"),
    ("eval", ["tracker.output_policy.combine=mean"],
     r"^tracker\.output_policy\.combine=mean: must be 'arithmetic' or 'geometric'$"),
    ("eval", ["input_stage.score_threshold=2"], r"^input_stage\.score_threshold=2: must lie in \[0, 1\]$"),
    ("eval", ["input_stage.max_boxes=many"], r"^input_stage\.max_boxes=many: expected an integer or null$"),
    ("eval", ["eval.processes=0"], r"^eval\.processes=0: must be at least 1$"),
    ("eval", ["eval.device=gpu"], r"^eval\.device='gpu': must be cpu, cuda, cuda:N or auto"),
    ("eval", ["eval.meta.use_lidar=yes"], r"^eval\.meta\.use_lidar=yes: expected true or false$"),
    ("eval", ["eval.fats=true"], r"^eval\.fats=true: unknown key; did you mean eval\.fast\?$"),
    ("eval", ["data.roi_half_width=-5"], r"^data\.roi_half_width=-5: must be positive$"),
    ("eval", ["a=b=c"], r"^a=b=c: not an override Hydra can parse \(.*\); a value holding spaces, = or , is quoted"),
    ("eval", ["-m", "experiment=bp,nope"], r"^experiment=nope: no such option of experiment; \(experiment: "),
    # Hydra's basic sweeper passes a glob() inside a list on as the value '{include:[...],exclude:[]}' and fails
    ("train", ["-m", "experiment=nebp,glob(ablation_*)"],
     (r"^experiment=nebp,glob\(ablation_\*\): Hydra's sweeper does not expand a glob\(\) inside a list of values; "
      r"one glob takes them all: 'experiment=glob\(\[nebp,ablation_\*\]\)'$")),
    ("train", ["-m", "experiment=nebp_pluss,glob(ablation_*)"],
     r"^experiment=nebp_pluss: no such option of experiment; did you mean experiment=nebp_plus\? \(experiment: "),
    ("train", ["-m", "experiment=glob([nebp,ablaton_*])"],
     r"^experiment=glob\(\[nebp,ablaton_\*\]\): ablaton_\* matches no option of experiment; \(experiment: abl"),
    ("train", ["-m", "experiment=glob([nebp,nebp_pluss])"],
     r"^experiment=glob\(\[nebp,nebp_pluss\]\): nebp_pluss matches no option of experiment; did you mean nebp_plus\?"),
    ("eval", ["experiment=bp", "seed=0,1"], r"^seed=0,1: a sweep over several values runs with -m \(--multirun\)"),
]


@pytest.fixture
def clean_dir(tmp_path, monkeypatch):
    """The working directory and the data cache of a command; both must stay empty. The run itself fails the
    test at once should a bad command line get through."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("NEBP_DATA_CACHE", str(tmp_path / "cache"))

    def started(*args, **kwargs):
        raise AssertionError("the run started")

    monkeypatch.setattr("nebp_lightning.cli.run_train", started)
    monkeypatch.setattr("nebp_lightning.cli.run_eval", started)
    return tmp_path


@pytest.mark.parametrize("command,args,message", BAD, ids=[" ".join(args) for _, args, _ in BAD])
def test_a_bad_command_line_is_one_line_and_exit_code_2_before_anything_is_written(command, args, message,
                                                                                   clean_dir, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [f"{command}.py", *args])
    with pytest.raises(SystemExit) as exit_info:
        (commands.train if command == "train" else commands.evaluate)()
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), captured.err
    assert re.search(message, lines[0].removeprefix("Error: ")), lines[0]
    assert not list(clean_dir.iterdir())


@pytest.mark.parametrize("script,args,message", [
    ("train.py", ["trainer.max_epochs=ten"], "Error: trainer.max_epochs=ten: expected an integer or null"),
    ("eval.py", ["experiment=bp", "tracker.paramz.gate_sigma=3"],
     "Error: tracker.paramz.gate_sigma=3: unknown key; did you mean tracker.params.gate_sigma?"),
])
def test_the_scripts_exit_2_with_the_one_line(script, args, message, tmp_path):
    env = {**os.environ, "NEBP_DATA_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, str(ROOT / script), *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 2, proc.stderr
    (line,) = proc.stderr.splitlines()
    assert line.startswith(message), proc.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("sweep", ["experiment=glob([nebp,ablation_*])", "experiment=nebp,glob(ablation_*)"])
def test_every_choice_of_a_glob_sweep_is_checked(sweep, monkeypatch):
    """The glob() of several values and patterns passes, the list holding a glob() is refused after the same
    checks (its did-you-mean for a typo first): each choice is composed and checked."""
    from nebp_lightning import preflight

    checked = []
    job_problem = preflight.job_problem

    def recorded(config_name, overrides):
        checked.append([o for o in overrides if o.startswith("experiment=")])
        return job_problem(config_name, overrides)

    monkeypatch.setattr(preflight, "job_problem", recorded)
    problem = preflight.command_line_problem("train", ["-m", sweep])
    ablations = [name for name in _options("experiment") if name.startswith("ablation_")]
    assert len(ablations) == 4 and sorted(checked) == sorted([[f"experiment={name}"] for name in ["nebp", *ablations]])
    assert (problem is None) == sweep.startswith("experiment=glob(")


def composed(command, overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(command, overrides=overrides, return_hydra_config=True)


def _options(group):
    return sorted(path.stem for path in (CONFIG_DIR / group).glob("*.yaml"))


@pytest.mark.parametrize("command,overrides", [
    *[("train", [f"experiment={name}"]) for name in _options("experiment") if not name.startswith(("bp", "oracle"))],
    *[("eval", [f"experiment={name}"]) for name in _options("experiment")],
    *[("train", [f"debug={name}"]) for name in _options("debug")],
    *[("train", [f"data={name}"]) for name in _options("data")],
    *[("eval", [f"hparams_search={name}"]) for name in ("bp_optuna", "bp_policy")],
    *[("train", [f"hparams_search={name}"]) for name in ("loss_u", "nebp_optuna")],
    ("train", ["trainer=ddp", "model/scheduler=cosine", "callbacks=[default,early_stopping]", "logger=csv"]),
    ("train", ["trainer=ddp_multinode", "model/scheduler=step", "callbacks=[default,rich_progress_bar]"]),
    ("eval", ["experiment=nebp_plus", "ckpt_path=CKPT", "tracker.params.num_particles=500"]),
    ("eval", ["tracker=particle", "+tracker.classes.car.num_particles=50", "tracker.scale.survival_prob=2",
              "input_stage=off", "+input_stage.classes.car.nms_radius=1.0", "eval.scene_batch=4", "eval.device=auto",
              "logger=none", "+data.synthetic.pos_noise_std_near=0.3", "tracker.params.num_particles=1e4"]),
    ("train", ["+trainer.precision=bf16-mixed", "+trainer.accumulate_grad_batches=2", "trainer.devices=1",
               "model.optimizer._target_=torch.optim.SGD", "+model.optimizer.momentum=0.9", "data.window_length=null"]),
])
def test_every_package_config_and_valid_overrides_pass_the_check(command, overrides):
    check_config(composed(command, overrides), command)


class LaterNetworks:
    """A networks class added later (model.networks._target_ names it)."""

    def __init__(self, hops: int = 2, head: Callable[..., object] | None = None, *, bev: object = None,
                 u: float = 0.5) -> None:
        pass


def test_the_networks_and_their_components_take_their_constructors_arguments():
    """A networks class added later needs no schema: model.networks accepts its constructor's arguments but the
    keyword-only ones (which the module passes at run time), and a component below it those of its own class."""
    base = ["~model.networks", f"+model.networks._target_={__name__}.LaterNetworks", "+model.networks._partial_=true"]
    check_config(composed("train", [*base, "+model.networks.hops=3"]), "train")
    head = ["+model.networks.head._target_=nebp_lightning.nn.clutter.ClutterNetwork", "+model.networks.head.cross=true"]
    check_config(composed("train", [*base, *head]), "train")
    for extra, message in ((["+model.networks.hops=three"], r"^model\.networks\.hops=three: expected an integer$"),
                           (["+model.networks.u=0.3"], r"^model\.networks\.u=0\.3: unknown key"),
                           ([*head, "+model.networks.head.crosss=true"],
                            r"^model\.networks\.head\.crosss=true: unknown key; "
                            r"did you mean model\.networks\.head\.cross\?$"),
                           (["+model.networks.head.cross=true"],
                            r"^model\.networks\.head=\{cross:true\}: expected a component \(a node with _target_\) "
                            r"or null")):
        with pytest.raises(ConfigError, match=message):
            check_config(composed("train", [*base, *extra]), "train")
