"""Every tensor of a tracker step and of a training window follows the device of its inputs (the tracker's
state moves with `.to(device)` and with the LightningModule); parametrised over the devices present."""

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
          "pedestrian": ClassParams(**{**BASE, "meas_std_pos": 0.2}, detection_prob=0.8, driving_noise_std=0.5,
                                    score_log_ratio=(-1.0, -0.5, 0.0, 0.5, 1.0)),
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


NO_BEV_BIRTH = ["experiment=nebp_plus_heldout", "data.bev=none", "model.networks.use_support=true",
                "model.networks.use_cross_support=true", "model.networks.use_proximity=true",
                "model.networks.birth_false_alarm=true", "model.networks.clutter_intensity=true",
                "model.networks.clutter_claim=true", "model.networks.clutter_cross=true",
                "model.loss.false_alarm_gated=true"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend, overrides", [("gaussian", ["experiment=nebp_plus"]),
                                                ("particle", ["experiment=nebp_plus"]), ("gaussian", NO_BEV_BIRTH)],
                         ids=["gaussian", "particle", "gaussian-no-bev-birth-head"])
def test_module_moves_its_tracker_and_trains_a_window_on_its_device(backend, overrides, device, tmp_path,
                                                                    monkeypatch):
    """`LightningModule.to(device)` moves the tracker's state; a training window (tracker, hooks, networks,
    labels, losses; also without BEV maps, with the support and the birth head) then creates no tensor off
    that device, and the loss has gradients."""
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
    assert terms["loss"].device.type == device and "L_A" in terms and ("L_B" in terms) == (not bev_available)
    assert all(t.pos.existence.device.type == device for t in module.tracker.trackers.values())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def test_module_to_moves_the_tracker_to_the_module_device(monkeypatch):
    """The wiring behind the CUDA case above, checked on any machine: `.to` / `.cpu` reach the tracker."""
    from nebp_lightning.lit.module import NebpPlusModule

    module = NebpPlusModule(networks={}, tracker={"backend": "gaussian", "params": {}})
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
