"""The output policy (PO -> submitted box and tracking score), the tracker's miss count it reads, and the
per-class scale factors a sweep tunes."""

import random

import pytest
import torch

from nebp_lightning.bp import ClassParams
from nebp_lightning.bp.gaussian import GaussianClassTracker
from nebp_lightning.bp.params import scale_params
from nebp_lightning.bp.tracker import Tracks
from nebp_lightning.eval import OutputPolicy
from nebp_lightning.tracking import build_class_params

D = torch.float64


def tracks(existence, score, misses):
    n = len(existence)
    return Tracks(ids=torch.arange(n), state=torch.zeros(n, 6, dtype=D), existence=torch.tensor(existence, dtype=D),
                  declared=torch.tensor(existence, dtype=D) > 0.5, size=torch.ones(n, 3, dtype=D),
                  height=torch.zeros(n, dtype=D), yaw=torch.zeros(n, dtype=D), score=torch.tensor(score, dtype=D),
                  misses=torch.tensor(misses, dtype=torch.long))


def test_the_default_policy_scores_every_po_as_before_bit_for_bit():
    """(r + s) / 2 of existence r and detection score s, every PO with r >= 0.01: the submissions before the
    policy existed (tracking_score = 0.5 * (r + s))."""
    rnd = random.Random(0)
    r = [rnd.random() for _ in range(2000)] + [0.01, 0.0099999]
    s = [rnd.random() for _ in range(len(r))]
    boxes = OutputPolicy().submit(tracks(r, s, [rnd.randrange(5) for _ in r]), "car", "s0")
    kept = [k for k, value in enumerate(r) if value >= 0.01]
    assert [b.tracking_id for b in boxes] == [f"car-{k}" for k in kept]
    assert [b.tracking_score for b in boxes] == [0.5 * (r[k] + s[k]) for k in kept]  # exact, not approx
    assert all(type(b.tracking_score) is float for b in boxes)


def test_missed_pos_are_decayed_and_dropped_after_max_missed():
    policy = OutputPolicy(submit_threshold=0.1, existence_weight=0.25, missed_decay=0.5, max_missed=2)
    boxes = policy.submit(tracks([0.8, 0.8, 0.8, 0.8, 0.05], [0.4] * 5, [0, 1, 2, 3, 0]), "car", "s0", "scene-")
    assert [b.tracking_id for b in boxes] == ["scene-car-0", "scene-car-1", "scene-car-2"]
    base = 0.25 * 0.8 + 0.75 * 0.4
    assert [b.tracking_score for b in boxes] == pytest.approx([base, base / 2, base / 4], rel=1e-15)


def test_geometric_combination_and_its_limits():
    policy = OutputPolicy(combine="geometric", existence_weight=0.3)
    (box,) = policy.submit(tracks([0.5], [0.8], [0]), "pedestrian", "s0")
    assert box.tracking_score == pytest.approx(0.5**0.3 * 0.8**0.7, rel=1e-15)
    only_existence = OutputPolicy(combine="geometric", existence_weight=1.0)
    assert only_existence.submit(tracks([0.5], [0.0], [0]), "car", "s0")[0].tracking_score == 0.5


@pytest.mark.parametrize("values, message", [
    ({"combine": "harmonic"}, "combine must be 'arithmetic' or 'geometric'"),
    ({"existence_weight": 1.5}, r"existence_weight must be a number in \[0.0, 1.0\]"),
    ({"missed_decay": 0.0}, "missed_decay must be positive"),
    ({"max_missed": -1}, "max_missed must be a non-negative integer or null"),
    ({"max_misses": 3}, r"unknown setting\(s\) \['max_misses'\]"),
])
def test_bad_policy_settings_name_the_setting(values, message):
    with pytest.raises(ValueError, match=message):
        OutputPolicy.from_config(values)


def test_config_settings_override_a_params_file_policy_and_null_keeps_it():
    from_file = {"submit_threshold": 0.2, "combine": "geometric", "max_missed": 3}
    policy = OutputPolicy.from_config({"submit_threshold": None, "max_missed": 5, "combine": None}, from_file)
    assert policy == OutputPolicy(submit_threshold=0.2, combine="geometric", max_missed=5)
    assert OutputPolicy.from_config(None, policy.as_dict()) == policy  # the file section round-trips


def test_the_tracker_counts_consecutive_steps_without_a_detection():
    tracker = GaussianClassTracker(ClassParams(survival_prob=0.99, prune_threshold=1e-6))
    z = lambda t: torch.tensor([[t, 0.0, 1.0, 0.0]], dtype=D)  # noqa: E731
    none = torch.zeros(0, 4, dtype=D)
    steps = [z(0.0), none, none, z(1.5), none]
    misses = [tracker.step(frame, 0.5 * k).misses.tolist()[:1] for k, frame in enumerate(steps)]
    assert misses == [[0], [1], [2], [0], [1]]


def test_scale_multiplies_every_class_value_and_the_complement_of_probabilities():
    params = ClassParams(survival_prob=0.96, detection_prob=0.8, driving_noise_std=2.0)
    scaled = scale_params(params, {"survival_prob": 0.5, "detection_prob": 2.0, "driving_noise_std": 1.5})
    assert scaled.survival_prob == pytest.approx(0.98) and scaled.detection_prob == pytest.approx(0.6)
    assert scaled.driving_noise_std == 3.0 and scaled.birth_mean == params.birth_mean
    assert scale_params(params, {"survival_prob": 100.0}).survival_prob == 1e-3  # kept a probability
    built = build_class_params({}, {"car": {"birth_mean": 0.2}}, {"car": {"birth_mean": 0.1}, "bus": {"birth_mean": 0.3}},
                               classes=("car", "bus"), scale={"birth_mean": 0.5})
    assert built["car"].birth_mean == 0.1 and built["bus"].birth_mean == 0.15  # after estimates and overrides
    with pytest.raises(ValueError, match=r"tracker.scale: unknown tracker parameter\(s\) \['birth_rate'\]"):
        scale_params(params, {"birth_rate": 2.0})
