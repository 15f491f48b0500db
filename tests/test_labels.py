"""Training labels on hand-built frames: matching, PO identities over time (swaps, misses), targets."""

import itertools

import numpy as np
import pytest
import torch

from nebp_lightning.data.labels import (
    DEVKIT_GATE,
    IdentityLabeler,
    REFERENCE_GATE,
    annotation_gate,
    association_targets,
    false_alarm_targets,
    match_detections,
)

CAR = [1.9, 4.5, 1.6]  # reference gate 2.0 m
PED = [0.5, 0.4, 1.7]  # reference gate 0.6 m (clipped from below)


def test_gate_is_clipped_box_extent():
    sizes = [[1.9, 4.5, 1.6], [0.5, 0.4, 1.7], [1.0, 1.2, 1.0]]
    assert annotation_gate(sizes, REFERENCE_GATE).tolist() == [2.0, 0.6, 1.2]
    # the default is the devkit's true-positive distance, the same for every class
    assert annotation_gate(sizes).tolist() == [2.0, 2.0, 2.0]


def test_match_with_false_alarm_and_miss():
    # det 0 near gt 1, det 1 a false alarm, det 2 near gt 0; gt 2 missed
    det = torch.tensor([[10.3, 0.0], [50.0, 50.0], [0.0, 0.4]])
    gt = torch.tensor([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    assert match_detections(det, gt, torch.tensor([CAR, CAR, CAR])).tolist() == [1, -1, 0]


def test_match_is_one_to_one_and_respects_the_gate():
    # two detections near one pedestrian: the closer one wins, the other is a false alarm
    det = torch.tensor([[0.5, 0.0], [0.1, 0.0]])
    assert match_detections(det, torch.tensor([[0.0, 0.0]]), torch.tensor([PED])).tolist() == [-1, 0]
    # 0.7 m from a pedestrian is outside its reference 0.6 m gate but inside a car's 2 m gate
    det = torch.tensor([[0.7, 0.0]])
    assert match_detections(det, torch.tensor([[0.0, 0.0]]), torch.tensor([PED]), REFERENCE_GATE).tolist() == [-1]
    assert match_detections(det, torch.tensor([[0.0, 0.0]]), torch.tensor([CAR]), REFERENCE_GATE).tolist() == [0]
    # the devkit's gate: a hit for the pedestrian up to 2 m, as the tracking evaluation counts it
    assert match_detections(det, torch.tensor([[0.0, 0.0]]), torch.tensor([PED])).tolist() == [0]
    assert match_detections(torch.tensor([[2.1, 0.0]]), torch.tensor([[0.0, 0.0]]), torch.tensor([PED])).tolist() == [-1]


def test_match_empty_inputs():
    assert match_detections(torch.zeros(0, 2), torch.zeros(3, 2), torch.ones(3, 3)).tolist() == []
    assert match_detections(torch.zeros(2, 2), torch.zeros(0, 2), torch.zeros(0, 3)).tolist() == [-1, -1]


def _brute_force(det, gt, gate):
    """Best partial one-to-one matching within gates: most pairs first, then least total distance."""
    best, best_key = None, None
    j, g = len(det), len(gt)
    for k in range(min(j, g) + 1):
        for rows in itertools.combinations(range(j), k):
            for cols in itertools.permutations(range(g), k):
                d = [np.linalg.norm(det[r] - gt[c]) for r, c in zip(rows, cols)]
                if any(dist > gate[c] for dist, c in zip(d, cols)):
                    continue
                key = (-k, sum(d))
                if best_key is None or key < best_key:
                    best_key, best = key, dict(zip(rows, cols))
    return [best.get(r, -1) for r in range(j)]


@pytest.mark.parametrize("gate", [DEVKIT_GATE, REFERENCE_GATE])
@pytest.mark.parametrize("seed", range(12))
def test_match_agrees_with_brute_force(seed, gate):
    rng = np.random.default_rng(seed)
    det = rng.uniform(0, 4, size=(rng.integers(0, 5), 2))
    gt = rng.uniform(0, 4, size=(rng.integers(0, 5), 2))
    size = rng.uniform(0.3, 2.5, size=(len(gt), 3))
    assert match_detections(det, gt, size, gate).tolist() == _brute_force(det, gt, annotation_gate(size, gate))


def test_identity_labeler_keeps_swaps_misses_and_reassigns():
    lab = IdentityLabeler()
    two_cars = torch.tensor([CAR, CAR])
    # frame 0: two POs on two annotations
    out = lab.update([10, 11], [[0.0, 0.0], [10.0, 0.0]], [0, 1], [[0.2, 0.0], [10.0, 0.3]], two_cars)
    assert out.tolist() == [0, 1]
    # frame 1: the objects meet; each PO is inside both gates and keeps its identity although the
    # Hungarian assignment alone would swap them (PO 10 is closer to annotation 1)
    out = lab.update([10, 11], [[5.0, 0.3], [5.0, -0.3]], [0, 1], [[5.0, -0.5], [5.0, 0.5]], two_cars)
    assert out.tolist() == [0, 1]
    # frame 2: the tracker swapped: both POs left their annotations' gates, identities are re-assigned
    out = lab.update([10, 11], [[0.0, 5.0], [10.0, 5.0]], [0, 1], [[10.0, 5.0], [0.0, 5.0]], two_cars)
    assert out.tolist() == [1, 0]
    # frame 3: annotation 0 disappears (missed object): PO 11 loses its identity, PO 10 keeps 1;
    # a new PO 12 on top of annotation 1 gets nothing (annotation 1 is held by PO 10)
    out = lab.update([10, 11, 12], [[0.0, 5.5], [10.0, 5.5], [0.5, 5.5]], [1], [[0.0, 5.5]], torch.tensor([CAR]))
    assert out.tolist() == [1, -1, -1]
    # frame 4: annotation 0 is back near PO 12, not near PO 11: PO 12 takes it
    out = lab.update([10, 11, 12], [[0.0, 6.0], [10.0, 6.0], [3.0, 6.0]], [1, 0], [[0.0, 6.0], [3.5, 6.0]],
                     two_cars)
    assert out.tolist() == [1, -1, 0]
    # frame 5: PO 10 is pruned, PO 11 drifts onto the freed annotation 1 and takes it; order of POs is free
    out = lab.update([12, 11], [[3.0, 6.5], [1.0, 6.5]], [0, 1], [[3.5, 6.5], [0.0, 6.5]], two_cars)
    assert out.tolist() == [0, 1]


def test_identity_labeler_empty_and_reset():
    lab = IdentityLabeler()
    assert lab.update([], torch.zeros(0, 2), [], torch.zeros(0, 2), torch.zeros(0, 3)).tolist() == []
    assert lab.update([3], [[0.0, 0.0]], [], torch.zeros(0, 2), torch.zeros(0, 3)).tolist() == [-1]
    assert lab.update([3], [[0.0, 0.0]], [7], [[1.9, 0.0]], [CAR]).tolist() == [7]
    lab.reset()
    # after a reset PO 3 has no identity to keep: the closer PO 4 takes annotation 7
    assert lab.update([3, 4], [[0.0, 0.0], [1.8, 0.0]], [7], [[1.9, 0.0]], [CAR]).tolist() == [-1, 7]


def test_identity_labeler_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="po_ids"):
        IdentityLabeler().update([1, 2], [[0.0, 0.0]], [], torch.zeros(0, 2), torch.zeros(0, 3))


def test_association_and_false_alarm_targets():
    po = torch.tensor([3, -1, 5])
    meas = torch.tensor([5, -1, 3, 4])
    expected = torch.tensor([[0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]], dtype=torch.float64)
    assert torch.equal(association_targets(po, meas, dtype=torch.float64), expected)
    assert association_targets(po, torch.zeros(0, dtype=torch.long)).shape == (3, 0)
    assert false_alarm_targets(meas).tolist() == [1.0, 0.0, 1.0, 1.0]
