"""Checkpoints written before today's networks: those of the flat `model.networks` (the architecture named by
`model.architecture`, the networks by feature switches) load as today's components with the same weights and
outputs, and those naming a setting tried and removed since (docs/results.md, "Tried and not kept") load at its
kept value and are refused otherwise."""

import dataclasses

import lightning
import pytest
import torch

from nebp_lightning.errors import CheckpointError
from nebp_lightning.lit.checkpoint import load_module
from test_configs import _leaves
from test_eval_cli import training_module
from test_nn_networks import inputs

# conf/model/nebp_plus.yaml's and nebp.yaml's `networks` as they were before the networks were components
FLAT_NEBP_PLUS = {
    "use_affinity": True, "use_false_alarm": True, "use_motion": True, "use_box": True, "use_shape": True,
    "use_heat": True, "use_bp": True, "use_score": False, "use_class": False, "clutter_intensity": False,
    "clutter_hidden": [32, 32], "clutter_cross": False, "false_alarm_form": "coefficient", "patch_size": 8,
    "encoder_conv_channels": [32, 32], "encoder_hidden": [128], "encoder_statistics": False,
    "heat_class_aligned": False, "similarity_hidden": [64, 32], "weight_hidden": [128, 64], "affinity_hidden": [16, 16],
    "false_alarm_hidden": [128, 64], "motion_scale": [1.0, 1.0, 2.0, 2.0], "affinity_pairs": "gated", "box_scale": 1.0}
FLAT_NEBP = {
    "use_affinity": True, "use_false_alarm": True, "use_motion": True, "use_shape": True, "use_box": False,
    "use_heat": False, "use_bp": True, "use_score": True, "use_class": True, "class_dim": 8, "patch_size": 8,
    "encoder_conv_channels": [32, 32], "encoder_hidden": [128], "node_dim": 32, "edge_dim": 32, "gnn_hidden": [64],
    "false_alarm_hidden": [64, 32], "gnn_passes": 3, "gnn_exchanges": 1, "bp_iterations": 10, "affinity_pairs": "gated",
    "false_alarm_threshold": 0.5, "false_alarm_sharpness": None, "motion_scale": [10.0, 10.0, 2.0, 2.0],
    "box_scale": 1.0}
HELDOUT = dict(use_score=True, use_class=True, false_alarm_form="likelihood_ratio", encoder_statistics=True,
               heat_class_aligned=True)
# today's recipe -> (its architecture, its flat networks, the module's own settings) as the old configs gave them
RECIPES = {
    "nebp_plus": ("nebp_plus", FLAT_NEBP_PLUS, {}),
    "nebp_plus_heldout": ("nebp_plus", {**FLAT_NEBP_PLUS, **HELDOUT}, {}),
    "ablation_affinity_motion_bp": ("nebp_plus", {**FLAT_NEBP_PLUS, **HELDOUT, "use_false_alarm": False,
                                                  "use_box": False, "use_shape": False, "use_heat": False}, {}),
    "ablation_false_alarm_only": ("nebp_plus", {**FLAT_NEBP_PLUS, **HELDOUT, "use_affinity": False}, {}),
    "nebp_plus_nobev": ("nebp_plus", {**FLAT_NEBP_PLUS, "clutter_intensity": True, "clutter_cross": True},
                        {"clutter_lr": 0.01}),
    "nebp": ("nebp", FLAT_NEBP, {}),
}


def old_checkpoint(module, path, architecture, flat, **top):
    """`module` saved as the code before the components wrote it: the flat networks, model.architecture,
    model.clutter_lr and model.plot_every_n_epochs among the hyper-parameters."""
    hparams = {key: value for key, value in dict(module.hparams).items() if key != "networks"}
    hparams.update(networks=dict(flat), architecture=architecture, plot_every_n_epochs=1,
                   clutter_lr=top.pop("clutter_lr", 1.0e-2), **top)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": hparams, "epoch": 0,
                "pytorch-lightning_version": lightning.__version__}, path)
    return path


def outputs(networks, bev):
    """The networks' outputs on one random class and frame (POs with their existence and class, as the clutter
    network reads them)."""
    torch.manual_seed(3)  # `inputs` draws the POs' boxes from the global stream
    data = inputs(4, 5, seed=3)
    po = networks.po_features(data["po_motion"], data["po_box"], *(data["po_patches"] if bev else (None, None)),
                              class_name="car")
    po = dataclasses.replace(po, existence=torch.rand(4, dtype=torch.float64), class_index=torch.full((4,), 2))
    meas = networks.measurement_features(data["det"], *(data["meas_patches"] if bev else (None, None)),
                                         class_name="car")
    with torch.no_grad():
        return networks(data["beta"], data["xi"], po, meas, data["beta"][:, 1:] > 0)


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_a_checkpoint_of_flat_networks_loads_as_components_with_its_weights_and_outputs(recipe, tmp_path):
    architecture, flat, top = RECIPES[recipe]
    torch.manual_seed(0)
    module = training_module(tmp_path, f"experiment={recipe}")
    bev = module.hparams.bev_available and module.networks.encoder is not None
    torch.manual_seed(1)
    for parameter in module.networks.parameters():  # away from the start, so that every weight matters
        parameter.data.normal_(0.0, 0.3)
    loaded = load_module(old_checkpoint(module, tmp_path / "old.ckpt", architecture, flat, **top), None, None)
    translated = _leaves(loaded.hparams["networks"])
    assert {key: translated.get(key) for key in _leaves(module.hparams["networks"])} \
        == _leaves(module.hparams["networks"])  # today's recipe, each of its keys (the others at their defaults)
    assert [name for name, _ in loaded.networks.named_parameters()] == \
        [name for name, _ in module.networks.named_parameters()]
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), module.state_dict().values()))
    if getattr(module.networks, "clutter", None) is not None:
        assert loaded.networks.clutter.lr == module.networks.clutter.lr == 0.01
    module.eval()
    for field, value in outputs(module.networks, bev)._asdict().items():
        again = getattr(outputs(loaded.networks, bev), field)
        assert (value is None and again is None) or torch.equal(value, again), field


def test_a_checkpoint_naming_removed_settings_loads_at_their_kept_values_and_is_refused_otherwise(tmp_path):
    """A checkpoint written before the settings of docs/results.md ("Tried and not kept") were removed names them
    among its hyper-parameters: at today's behaviour it loads with its weights and without them; trained with one
    switched on, a CheckpointError names the checkpoint and the setting."""
    module = training_module(tmp_path, class_params={"car": {"clutter_mean": 2.0}})

    def checkpoint(name, **changes):
        path = old_checkpoint(module, tmp_path / name, "nebp_plus",
                              {**FLAT_NEBP_PLUS, "use_support": False, "range_scale": 54.0, "false_alarm_shape": True,
                               "false_alarm_max_ratio": None},
                              loss={**module.hparams["loss"], "state_weight": 0.0, "false_alarm_gated": False},
                              tracker={**module.hparams["tracker"], "score_likelihood": False},
                              class_params={"car": {"clutter_mean": 2.0, "score_log_ratio": [0.5, -0.5]}},
                              detach_between_frames=False, affinity_lr_scale=1.0)
        hparams = torch.load(path, weights_only=True)
        for key, value in changes.items():
            section, _, field = key.rpartition(".")
            (hparams["hyper_parameters"][section] if section else hparams["hyper_parameters"])[field] = value
        torch.save(hparams, path)
        return path

    loaded = load_module(checkpoint("old.ckpt"), None, None)
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), module.state_dict().values()))
    assert "state_weight" not in loaded.hparams["loss"] and "score_likelihood" not in loaded.hparams["tracker"]
    assert loaded.class_params["car"].clutter_mean == 2.0
    for key, value, named in (("networks.use_support", True, "model.networks.use_support=True"),
                              ("networks.false_alarm_shape", False, "model.networks.false_alarm_shape=False"),
                              ("loss.state_weight", 1.0, "model.loss.state_weight=1.0"),
                              ("tracker.score_likelihood", True, "tracker.score_likelihood=True"),
                              ("detach_between_frames", True, "model.detach_between_frames=True")):
        path = checkpoint(f"{key}.ckpt", **{key: value})
        with pytest.raises(CheckpointError, match=rf"ckpt_path={path} was trained with {named}, a setting that was "
                                                  r"tried and removed \(docs/results.md"):
            load_module(path, None, None)
