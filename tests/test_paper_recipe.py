"""experiment=paper, the paper's recipe: its switches against experiment=nebp_plus, NEBP's labels
(data.label_gate=reference), L_A over every pair of a class (model.networks.affinity.pairs=all), and a run."""

from functools import partial
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nebp_lightning.cli import build_training, run_train, to_plain
from nebp_lightning.data.frames import ClassDetections, GroundTruthBox
from nebp_lightning.data.labels import DEVKIT_GATE, REFERENCE_GATE, IdentityLabeler, label_detections, label_gate
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn import AffinityNetwork, BevEncoder, NebpPlusNetworks
from test_configs import _leaves, composed
from test_nn_networks import D, features, inputs
from test_train import compose_train

# what experiment=paper sets beyond experiment=nebp_plus, and nothing else (docs/architecture.md)
PAPER_SWITCHES = {
    "task_name": ("nebp_plus", "paper"), "tags": (["nebp_plus"], ["nebp_plus", "paper"]),
    "tracker.backend": ("gaussian", "particle"), "tracker.params.num_particles": (None, 10000),
    "tracker.params.rejuvenation_ess": (None, 0.0), "tracker.params.lazy_births": (None, True),
    "tracker.output_policy.submit_threshold": (None, 0.5),
    "data.label_gate": ("devkit", "reference"), "data.window_length": (8, 1),
    "model.networks.affinity.motion_scale": ([1.0, 1.0, 2.0, 2.0], [1.0, 1.0, 1.0, 1.0]),
    "model.networks.affinity.pairs": ("gated", "all"),
}
# the settings "not in the paper", off in both: D_Far reads the paper's inputs (box, shape, heat; not score, class)
NOT_IN_THE_PAPER = {"model.networks.false_alarm.inputs": ["box", "shape", "heat"],
                    "model.networks.false_alarm.form": "coefficient", "model.networks.encoder.statistics": False,
                    "model.networks.encoder.heat_class_aligned": False, "model.networks.clutter": None,
                    "tracker.estimate_outliers": False}


@pytest.mark.parametrize("command", ["train", "eval"])
def test_the_paper_recipe_differs_from_nebp_plus_in_the_listed_switches_only(command, tmp_path):
    leaves = {name: _leaves(to_plain(composed(command, [f"experiment={name}"], tmp_path)))
              for name in ("nebp_plus", "paper")}
    assert set(leaves["paper"]) == set(leaves["nebp_plus"])
    changed = {k: (leaves["nebp_plus"][k], v) for k, v in leaves["paper"].items() if leaves["nebp_plus"][k] != v}
    assert changed == PAPER_SWITCHES
    assert {k: leaves["paper"][k] for k in NOT_IN_THE_PAPER} == NOT_IN_THE_PAPER
    assert leaves["paper"]["tracker.params.declare_threshold"] == 0.5
    assert leaves["paper"]["model.networks.affinity.features"] == ["motion", "box", "shape", "heat", "bp"]
    assert leaves["paper"]["model.networks._target_"] == "nebp_lightning.nn.nebp_plus.NebpPlusNetworks"


def _pedestrian(xy, instance=0):
    return GroundTruthBox(instance=instance, tracking_name="pedestrian", xy=xy,
                          size=(0.6, 0.7, 1.7), velocity=(0.0, 0.0), yaw=0.0)


def test_nebp_labels_call_a_detection_beyond_the_objects_extent_a_false_alarm():
    """A pedestrian (0.7 m long) with detections 0.5 m and 1.5 m away: the devkit's 2 m gate labels both true
    (the nearer matched), NEBP's clip(max(w, l), 0.6, 2.0) = 0.7 m labels the far one a false alarm alone."""
    truth = [_pedestrian((10.0, 0.0), 4), _pedestrian((30.0, 0.0), 5)]
    z = torch.tensor([[10.5, 0.0, 0.0, 0.0], [31.5, 0.0, 0.0, 0.0]], dtype=D)
    dets = ClassDetections(z=z, size=torch.ones(2, 3, dtype=D), height=torch.zeros(2), yaw=torch.zeros(2),
                           score=torch.ones(2))
    assert label_detections(dets, truth, "pedestrian").gt_instance.tolist() == [4, 5]
    assert label_detections(dets, truth, "pedestrian", REFERENCE_GATE).gt_instance.tolist() == [4, -1]
    labeler = IdentityLabeler(REFERENCE_GATE)
    gt_xy, gt_size = np.array([[10.0, 0.0], [30.0, 0.0]]), np.array([[0.6, 0.7, 1.7]] * 2)
    assert labeler.update([1, 2], np.array([[10.5, 0.0], [31.5, 0.0]]), [4, 5], gt_xy, gt_size).tolist() == [4, -1]
    assert IdentityLabeler().update([1, 2], np.array([[10.5, 0.0], [31.5, 0.0]]), [4, 5], gt_xy,
                                    gt_size).tolist() == [4, 5]
    assert label_gate("devkit") == DEVKIT_GATE and label_gate("reference") == REFERENCE_GATE
    with pytest.raises(ConfigError, match="data.label_gate must be one of"):
        label_gate("nebp")


def test_nebp_plus_scores_every_pair_of_a_class_but_enhances_the_gated_ones_only():
    data = inputs(4, 5, seed=1)
    mask = data["beta"][:, 1:] > 0
    assert bool((~mask).any())
    torch.manual_seed(0)
    nets = {pairs: NebpPlusNetworks(encoder=partial(BevEncoder, conv_channels=(4, 4), hidden=(16,)),
                                    affinity=partial(AffinityNetwork, pairs=pairs)) for pairs in ("gated", "all")}
    nets["all"].load_state_dict(nets["gated"].state_dict())
    for net in nets.values():
        net.init_near_bp(affinity_bias=5.0, false_alarm_bias=3.0)
    out = {k: net(data["beta"], data["xi"], *features(net, data), mask) for k, net in nets.items()}
    assert bool((out["gated"].f_rho[~mask] == 0).all()) and bool((out["all"].f_rho[~mask] != 0).all())
    torch.testing.assert_close(out["all"].f_rho[mask], out["gated"].f_rho[mask])
    torch.testing.assert_close(out["all"].beta_enh, out["gated"].beta_enh)  # relu(f_rho) on gated pairs only
    assert bool((out["all"].beta_enh[:, 1:][~mask] == 0).all())


def test_the_paper_recipe_builds_labels_and_trains_as_listed(data_cache, tmp_path):
    """What train.py builds from experiment=paper: the particle tracker at 10^4 particles, the datamodule labelling
    with NEBP's gate (detections, and the module's PO identities), windows of one frame, L_A over every pair of a
    class; then train.py runs it (one window, one validation scene)."""
    cfg = compose_train(["experiment=paper", "debug=fdr", "data.window_length=1"], tmp_path)  # the recipe's (TINY: 4)
    datamodule, module, *_ = build_training(cfg, tmp_path / "built")
    assert module.tracker_cfg["backend"] == "particle"
    assert {p.num_particles for p in module.class_params.values()} == {10000}
    assert module.output_policy.submit_threshold == 0.5 and module.networks.affinity_pairs == "all"
    assert datamodule.label_gate == REFERENCE_GATE and datamodule.train_source.label_gate == REFERENCE_GATE
    module._trainer = SimpleNamespace(datamodule=datamodule)  # what Lightning's fit gives setup
    module.setup("fit")
    module._trainer = None
    assert module.label_gate == REFERENCE_GATE and module._labels._labelers["car"].gate == REFERENCE_GATE
    captured = []
    losses = module._losses
    module._losses = lambda record, po_instance: captured.append(record) or losses(record, po_instance)
    windows = iter(datamodule.train_dataloader())
    for _ in range(3):  # the first frame of a scene has no legacy PO yet
        window = next(windows)
        assert len(window.frames) == 1
        terms = module.unroll(window)
    assert "L_A" in terms and "L_F" in terms
    scored = [r for r in captured if len(r.context.legacy)]
    assert scored and any(bool((~r.context.pair_mask).any()) for r in scored)
    for record in scored:  # every pair of the class is scored, inside the gate or not
        assert bool((record.out.f_rho != 0).all())
    metrics = run_train(compose_train(["experiment=paper", "debug=fdr"], tmp_path / "run"), tmp_path / "run")
    assert 0.0 <= metrics["amota"] <= 1.0
