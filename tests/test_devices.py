"""Every tensor of a tracker step and of a training window follows the device of its inputs (the tracker's
state moves with `.to(device)` and with the LightningModule), also through eval.py with eval.device;
parametrised over the devices present."""

import json
import re
from pathlib import Path

import pytest
import torch

from devices import DEVICES, BareConstructorError, no_bare_constructors
from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianMultiClassTracker
from nebp_lightning.bp.tracker import ClassTracker, MultiClassTracker
from test_tracker import DT, simulate_scene

D = torch.float64
BASE = dict(num_particles=200, clutter_mean=2.0, meas_std_pos=0.3, meas_std_vel=0.5, survival_prob=0.99,
            clutter_vel_max=10.0, birth_mean=0.05)
PARAMS = {"car": ClassParams(**BASE, driving_noise_std=1.0, outlier_prob=0.1, outlier_scale=4.0),  # mixture noise
          "pedestrian": ClassParams(**{**BASE, "meas_std_pos": 0.2}, detection_prob=0.8, driving_noise_std=0.5),
          "bus": ClassParams(**BASE)}
IDENTITY = {name: (lambda ctx: (ctx.messages.beta, ctx.xi)) for name in PARAMS}


def frames(num_frames=8):
    for k, ((z_car, _), (z_ped, _)) in enumerate(zip(simulate_scene(3, num_frames), simulate_scene(4, num_frames))):
        yield k * DT, {"car": torch.tensor(z_car, dtype=D), "pedestrian": torch.tensor(z_ped, dtype=D)}


def on(device, detections):
    return {name: z.to(device) for name, z in detections.items()}


def test_the_check_catches_a_constructor_without_device():
    """The check itself: a bare constructor in the project's code raises, one with device= does not."""
    from nebp_lightning.data.frames import ClassDetections

    z = torch.zeros(2, 4, dtype=D)
    with no_bare_constructors():
        ClassDetections.from_z(z)  # builds its boxes with z's device
        with pytest.raises(BareConstructorError, match="torch.zeros without device= at .*frames.py"):
            exec(compile("torch.zeros(3)", __import__("nebp_lightning.data.frames").data.frames.__file__, "exec"))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("hooks", [False, True], ids=["batched", "per-class"])
@pytest.mark.parametrize("make", [MultiClassTracker, GaussianMultiClassTracker], ids=["particle", "gaussian"])
def test_tracker_steps_create_every_tensor_on_the_inputs_device(make, hooks, device):
    tracker = make(PARAMS, seed=0).to(device)
    reference = make(PARAMS, seed=0)
    with no_bare_constructors():
        for timestamp, detections in frames():
            out = tracker.step(on(device, detections), timestamp, (0.0, 0.0), IDENTITY if hooks else None)
            want = reference.step(detections, timestamp, (0.0, 0.0), IDENTITY if hooks else None)
            for name, tracks in out.items():
                for field, value in vars(tracks).items():
                    assert value.device.type == device, (name, field, value.device)
                if make is GaussianMultiClassTracker or device == "cpu":  # the same random stream on the CPU
                    torch.testing.assert_close(tracks.state.cpu(), want[name].state, rtol=1e-9, atol=1e-9)
                    torch.testing.assert_close(tracks.existence.cpu(), want[name].existence, rtol=1e-9, atol=1e-12)
    assert len(out["car"]) > 2 and len(out["pedestrian"]) > 2
    assert tracker.trackers["car"].pos.existence.device.type == device


@pytest.mark.parametrize("device", DEVICES)
def test_class_tracker_with_an_enhancement_hook_on_the_inputs_device(device):
    tracker = ClassTracker(PARAMS["car"], seed=1).to(device)
    scale = torch.tensor(0.7, dtype=D, device=device, requires_grad=True)

    def enhance(ctx):
        assert ctx.pair_mask.device.type == device and ctx.predicted_estimate.device.type == device
        return torch.cat([ctx.messages.beta[:, :1], scale * ctx.messages.beta[:, 1:]], 1), ctx.xi

    with no_bare_constructors():
        for timestamp, detections in frames(5):
            tracks = tracker.step(detections["car"].to(device), timestamp, (0.0, 0.0), enhance)
    tracks.existence.sum().backward()
    assert scale.grad is not None and float(scale.grad.abs()) > 0
    assert tracker.pos.particles.device.type == device


NO_BEV = ["experiment=nebp_plus_nobev", "model.networks.false_alarm.inputs=[box,score,class]",
          "model.networks.false_alarm.form=likelihood_ratio"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend, overrides", [("gaussian", ["experiment=nebp_plus"]),
                                                ("particle", ["experiment=nebp_plus"]), ("gaussian", NO_BEV)],
                         ids=["gaussian", "particle", "gaussian-no-bev-clutter"])
def test_module_moves_its_tracker_and_trains_a_window_on_its_device(backend, overrides, device, tmp_path,
                                                                    monkeypatch):
    """`LightningModule.to(device)` moves the tracker's state; a training window (tracker, hooks, networks,
    labels, losses; also without BEV maps, with D_Clu, its cross-class input and D_Far's score and class) then
    creates no tensor off that device, and the loss has gradients."""
    import hydra

    from test_train import compose_train
    from nebp_lightning.cli import make_datamodule, to_plain
    from nebp_lightning.lit.enhancer import make_bev_source

    monkeypatch.setenv("NEBP_DATA_CACHE", str(tmp_path / "cache"))
    cfg = compose_train([*overrides, f"tracker={backend}", "tracker.params.num_particles=50"], tmp_path)
    datamodule = make_datamodule(cfg)
    datamodule.setup("fit")
    bev_available = cfg.data.bev != "none"
    module = hydra.utils.instantiate(cfg.model, tracker=to_plain(cfg.tracker), class_params={},
                                     bev_available=bev_available, init_bias={"affinity": 0.5, "false_alarm": 0.0})
    module.bev = make_bev_source(datamodule.bev, datamodule.dataroot)
    module.to(device)
    assert module.tracker.device.type == device
    window = next(iter(datamodule.train_dataloader()))
    with no_bare_constructors():
        terms = module.unroll(window)
        terms["loss"].backward()
    assert terms["loss"].device.type == device and "L_A" in terms and ("L_C" in terms) == (not bev_available)
    assert all(t.pos.existence.device.type == device for t in module.tracker.trackers.values())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def test_module_to_moves_the_tracker_to_the_module_device(monkeypatch):
    """The wiring behind the CUDA case above, checked on any machine: `.to` / `.cpu` reach the tracker."""
    from nebp_lightning.lit.module import NebpPlusModule
    from nebp_lightning.nn import NebpPlusNetworks

    module = NebpPlusModule(networks=NebpPlusNetworks, tracker={"backend": "gaussian", "params": {}})
    moved = []
    monkeypatch.setattr(module.tracker, "to", lambda device: moved.append(torch.device(device)))
    module.to("cpu")
    module.cpu()
    assert moved == [torch.device("cpu")] * 2


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("layout", ["dense", "pairs"])
def test_association_in_both_layouts_on_the_inputs_device(layout, device):
    from nebp_lightning.bp import association_marginals

    beta = torch.rand(30, 41, dtype=torch.float64, device=device) * (torch.rand(30, 41, device=device) > 0.8)
    beta[:, 0] += 0.1
    xi = 1.0 + torch.rand(40, dtype=torch.float64, device=device)
    with no_bare_constructors():
        p_legacy, p_new = association_marginals(beta, xi, num_iterations=5, tolerance=1e-9, layout=layout)
    assert p_legacy.device == beta.device and p_new.device == beta.device


# --- eval.py on eval.device -----------------------------------------------------------------------------------------

EVAL_RUNS = {"bp": ["experiment=bp"],  # the Gaussian BP, scenes stepping together (eval.scene_batch=auto)
             "bp-particle": ["experiment=bp", "tracker=particle", "tracker.params.num_particles=50"],
             "oracle": ["experiment=oracle"],
             "nebp_plus": ["experiment=nebp_plus"],  # ckpt_path added: a checkpoint of untrained networks
             "nebp_plus-store": ["experiment=nebp_plus"]}  # and data.bev=STORE (the `bev_store` fixture)


@pytest.fixture()
def bev_store(data_cache, tmp_path):
    """A BEV store of synth_test (test_eval_cli.SMALL_DATA) written with BevStoreWriter: the synthetic world's
    maps rendered around the ego (2 m cells), the cells kept around the split's detections."""
    from test_eval_cli import SMALL_DATA, compose_eval
    from nebp_lightning.cli import open_split, to_plain
    from nebp_lightning.data.bev import BevStoreWriter, SyntheticBev, detection_positions
    from nebp_lightning.data.resolve import resolve_data

    paths = resolve_data(to_plain(compose_eval([*SMALL_DATA, "data.split=synth_test"], tmp_path / "compose").data))
    source, world = open_split(paths, None, progress=False), SyntheticBev(paths.dataroot)
    with BevStoreWriter(tmp_path / "store", detection_positions(source, progress=False),
                        heat_layout=world.heat_layout) as writer:
        for scene in source.scene_tokens:
            for frame in source.raw_frames(scene):
                origin = (frame.ego_xy[0] - 54.0, frame.ego_xy[1] - 54.0)
                writer.add(frame.sample_token, *world.render_map(frame.sample_token, origin, 55, 55, 2.0), 2.0,
                           origin, 0.0)
    return tmp_path / "store"


def eval_on(device, overrides, out, monkeypatch):
    """run_eval with eval.device=device, every tracking step under `no_bare_constructors` (the frames are built
    before, on the host). Returns (the submission's results, {"tracker": device, "networks": device})."""
    from test_eval_cli import SMALL_DATA, compose_eval
    from nebp_lightning import tracking
    from nebp_lightning.cli import run_eval

    seen, track_scenes = {}, tracking.track_scenes

    def checked(scenes, tracker, submission, policy=None, enhance_for=None, *args, **kwargs):
        seen["tracker"] = tracker.device
        networks = getattr(enhance_for, "networks", None)
        if networks is not None:
            seen["networks"] = next(networks.parameters()).device
            seen["bev"] = type(enhance_for.bev).__name__
        with no_bare_constructors():
            return track_scenes(scenes, tracker, submission, policy, enhance_for, *args, **kwargs)

    command_line = [*overrides, f"eval.device={device}", *SMALL_DATA, "data.split=synth_test", "eval.fast=true",
                    "progress=false"]
    with monkeypatch.context() as patch:
        patch.setattr(tracking, "track_scenes", checked)
        run_eval(compose_eval(command_line, out), out, command_line)
    return json.loads((out / "tracking_results.json").read_text())["results"], seen


def assert_same_tracks(results, reference):
    assert results.keys() == reference.keys()
    for token, boxes in reference.items():
        assert [(b["tracking_id"], b["tracking_name"]) for b in results[token]] == \
            [(b["tracking_id"], b["tracking_name"]) for b in boxes], token
        for a, b in zip(results[token], boxes):
            assert a["translation"] == pytest.approx(b["translation"], abs=1e-6)
            assert a["tracking_score"] == pytest.approx(b["tracking_score"], abs=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("run", list(EVAL_RUNS))
def test_eval_tracks_on_eval_device_creating_no_tensor_off_it(run, device, data_cache, tmp_path, monkeypatch,
                                                               request):
    """eval.device: the checkpoint's networks and the tracker are on it, no tracking step creates a tensor
    without its input's device (BEV patches of the synthetic world or of a store included), and the tracks
    are the CPU's (the particle backend's random stream is the device's own: equal in distribution only)."""
    from test_eval_cli import save_checkpoint, training_module

    overrides = list(EVAL_RUNS[run])
    if run.startswith("nebp_plus"):
        module = training_module(tmp_path, "tracker=gaussian")
        overrides = [*overrides, f"ckpt_path={save_checkpoint(module, tmp_path / 'trained.ckpt')}"]
    if run == "nebp_plus-store":
        overrides.append(f"data.bev={request.getfixturevalue('bev_store')}")
    results, seen = eval_on(device, overrides, tmp_path / device, monkeypatch)
    assert seen["tracker"].type == device
    assert ("networks" in seen) == run.startswith("nebp_plus") and seen.get("networks", seen["tracker"]).type == device
    assert seen.get("bev") == {"nebp_plus": "SyntheticBev", "nebp_plus-store": "BevStore"}.get(run)
    assert sum(len(boxes) for boxes in results.values()) > 20
    if device != "cpu" and run != "bp-particle":
        reference, _ = eval_on("cpu", overrides, tmp_path / "cpu", monkeypatch)
        assert_same_tracks(results, reference)


@pytest.mark.parametrize("run", ["bp", "nebp_plus"])
def test_eval_device_reaches_the_checkpoint_and_the_tracker(run, data_cache, tmp_path, monkeypatch):
    """The wiring behind the CUDA cases above, checked on any machine: with a CUDA device present (simulated),
    eval.device=cuda loads the checkpoint onto cuda:0 and moves the tracker there (the spies keep both on the
    CPU, where this machine computes)."""
    from test_eval_cli import SMALL_DATA, compose_eval, save_checkpoint, training_module
    from nebp_lightning import cli
    from nebp_lightning.lit import checkpoint as lit_checkpoint
    from nebp_lightning.tasks import checkpoint_settings, evaluate

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    loaded, moved = [], []
    load_module, make_tracker = lit_checkpoint.load_module, evaluate.make_tracker

    def load_spy(*args, device="cpu"):
        loaded.append(torch.device(device))
        return load_module(*args, device="cpu")

    def make_spy(*args, **kwargs):
        tracker = make_tracker(*args, **kwargs)
        to = tracker.to
        tracker.to = lambda device: (moved.append(torch.device(device)), to("cpu"))[1]
        return tracker

    monkeypatch.setattr(lit_checkpoint, "load_module", lambda *args: load_spy(*args[:3], device=args[3]))
    for module in (evaluate, checkpoint_settings):  # BP's tracker, a checkpoint's
        monkeypatch.setattr(module, "make_tracker", make_spy)
    overrides = ["experiment=bp"]
    if run == "nebp_plus":
        ckpt = save_checkpoint(training_module(tmp_path, "tracker=gaussian"), tmp_path / "trained.ckpt")
        overrides = ["experiment=nebp_plus", f"ckpt_path={ckpt}"]
    out = tmp_path / "run"
    command_line = [*overrides, "eval.device=cuda", *SMALL_DATA, "eval.fast=true", "progress=false"]
    cli.run_eval(compose_eval(command_line, out), out, command_line)
    assert loaded == ([torch.device("cuda", 0)] if run == "nebp_plus" else [])
    assert moved == [torch.device("cuda", 0)]
    assert (out / "metrics_summary.json").is_file()


def test_device_values_against_the_machine(monkeypatch):
    """resolve_device and check_trainer_device against a machine of 0 or 2 CUDA devices (simulated)."""
    from nebp_lightning.device import check_trainer_device, resolve_device
    from nebp_lightning.errors import ConfigError

    for count in (0, 2):
        monkeypatch.setattr(torch.cuda, "is_available", lambda count=count: count > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda count=count: count)
        assert resolve_device("auto") == torch.device("cuda:0" if count else "cpu")
        assert resolve_device(None) == resolve_device("CPU") == torch.device("cpu")
        check_trainer_device({"accelerator": "cpu", "devices": 4})
        if count:
            assert resolve_device("cuda") == torch.device("cuda", 0) and resolve_device("cuda:1").index == 1
            check_trainer_device({"accelerator": "gpu", "devices": 2})
            with pytest.raises(ConfigError, match=re.escape("eval.device=cuda:2: this machine has 2 CUDA devices "
                                                            "(available: cpu, cuda:0, cuda:1)")):
                resolve_device("cuda:2")
            with pytest.raises(ConfigError, match=re.escape("trainer.devices=3: this machine has 2 CUDA devices")):
                check_trainer_device({"accelerator": "gpu", "devices": 3})
        else:
            with pytest.raises(ConfigError, match=re.escape("eval.device=cuda: this machine has no CUDA device "
                                                            "(available: cpu); use eval.device=cpu or eval.device=auto")):
                resolve_device("cuda")
            with pytest.raises(ConfigError, match=re.escape("trainer.accelerator=gpu: this machine has no CUDA device "
                                                            "(available: cpu); train on the CPU with trainer=cpu")):
                check_trainer_device({"accelerator": "gpu", "devices": 1})
        for bad in ("gpu", "cuda:x", "cuda:-1", 3):
            with pytest.raises(ConfigError, match="must be cpu, cuda, cuda:N or auto"):
                resolve_device(bad)


NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")


NO_GPU_MESSAGES = {
    "eval": "Error: eval.device=cuda: this machine has no CUDA device (available: cpu); use eval.device=cpu or "
            "eval.device=auto",
    "train": "Error: trainer.accelerator=gpu: this machine has no CUDA device (available: cpu); train on the CPU "
             "with trainer=cpu"}


@NO_GPU
def test_eval_py_on_cuda_without_a_gpu_is_one_line_before_any_data_is_read(tmp_path):
    """`eval.py ... eval.device=cuda` on a machine without one: exit code 2, one line naming the key, nothing
    generated (an empty data cache stays empty) and nothing written."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    cache, out = tmp_path / "cache", tmp_path / "out"
    cache.mkdir()
    env = {**os.environ, "NEBP_DATA_CACHE": str(cache), "MPLBACKEND": "Agg"}
    env.pop("HYDRA_FULL_ERROR", None)
    proc = subprocess.run([sys.executable, str(root / "eval.py"), "experiment=bp", "eval.device=cuda",
                           f"hydra.run.dir={out}"], cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert [line for line in proc.stderr.splitlines() if line.startswith("Error: ")] == [NO_GPU_MESSAGES["eval"]]
    assert not any(cache.iterdir())
    written = [p.name for p in out.iterdir() if p.is_file() and p.suffix != ".log"] if out.exists() else []
    assert not written  # the config check may refuse it before the run directory exists


@NO_GPU
def test_train_on_gpu_without_a_gpu_is_one_line_before_any_data_is_read(tmp_path, monkeypatch, capsys):
    """`train.py ... trainer=gpu` composes and, on a machine without a GPU, ends with exit code 2 and one line
    naming trainer.accelerator (the entry point's wrapper, in this process), before any data is generated."""
    from test_train import compose_train
    from nebp_lightning.cli import run_train
    from nebp_lightning.errors import exit_on_user_error

    cache, out = tmp_path / "cache", tmp_path / "out"
    cache.mkdir()
    monkeypatch.setenv("NEBP_DATA_CACHE", str(cache))
    cfg = compose_train(["experiment=nebp_plus", "trainer=gpu"], out)
    assert (cfg.trainer.accelerator, cfg.trainer.devices) == ("gpu", 1)
    with pytest.raises(SystemExit) as exit_info:
        exit_on_user_error(run_train)(cfg, out, ["experiment=nebp_plus", "trainer=gpu"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert [line for line in err.splitlines() if line.startswith("Error: ")] == [NO_GPU_MESSAGES["train"]]
    assert not any(cache.iterdir()) and (not out.exists() or not any(out.iterdir()))
