"""L_A and L_F (paper Sec. III-D) against hand computations, including the u weighting and empty classes."""

import math

import pytest
import torch

from nebp_lightning.nn import affinity_loss, false_alarm_loss

D = torch.float64


def sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def test_affinity_loss_matches_hand_computation():
    f_rho = torch.tensor([2.0, -1.0, 0.5, 0.0, 3.0], dtype=D)
    target = torch.tensor([1, 0, 1, 0, 0], dtype=torch.bool)
    loss = affinity_loss(f_rho, target)
    l_a1 = -(math.log(sigmoid(2.0)) + math.log(sigmoid(0.5))) / 2
    l_a2 = -(math.log(1 - sigmoid(-1.0)) + math.log(1 - sigmoid(0.0)) + math.log(1 - sigmoid(3.0))) / 3
    assert float(loss.l_a1) == pytest.approx(l_a1, rel=1e-12)
    assert float(loss.l_a2) == pytest.approx(l_a2, rel=1e-12)
    assert float(loss.total) == pytest.approx(l_a1 + l_a2, rel=1e-12)


def test_affinity_loss_is_class_balanced_on_a_matrix():
    # One true pair among six: it weighs as much as the five others together.
    f_rho = torch.zeros(2, 3, dtype=D)
    target = torch.zeros(2, 3, dtype=D)
    target[1, 2] = 1
    loss = affinity_loss(f_rho, target)
    assert float(loss.l_a1) == pytest.approx(math.log(2), rel=1e-12)
    assert float(loss.l_a2) == pytest.approx(math.log(2), rel=1e-12)


@pytest.mark.parametrize("target, expect_a1, expect_a2", [
    ([0.0, 0.0], 0.0, -(math.log(1 - sigmoid(1.0)) + math.log(1 - sigmoid(-2.0))) / 2),
    ([1.0, 1.0], -(math.log(sigmoid(1.0)) + math.log(sigmoid(-2.0))) / 2, 0.0),
])
def test_affinity_loss_with_one_class_missing(target, expect_a1, expect_a2):
    f_rho = torch.tensor([1.0, -2.0], dtype=D, requires_grad=True)
    loss = affinity_loss(f_rho, torch.tensor(target, dtype=D))
    assert loss.l_a1.item() == pytest.approx(expect_a1, rel=1e-12, abs=0)
    assert loss.l_a2.item() == pytest.approx(expect_a2, rel=1e-12, abs=0)
    loss.total.backward()
    assert bool(torch.isfinite(f_rho.grad).all()) and float(f_rho.grad.abs().sum()) > 0


def test_empty_inputs_give_zero_losses_that_backpropagate():
    f_rho = torch.zeros(0, dtype=D, requires_grad=True)
    f_omega = torch.zeros(0, dtype=D, requires_grad=True)
    a = affinity_loss(f_rho, torch.zeros(0))
    f = false_alarm_loss(f_omega, torch.zeros(0), u=0.5)
    for value in (*a, *f):
        assert value.item() == 0.0
    (a.total + f.total).backward()
    assert f_rho.grad.shape == (0,) and f_omega.grad.shape == (0,)


def test_false_alarm_loss_matches_hand_computation_with_u():
    f_omega = torch.tensor([0.9, 0.2, 0.6, 0.7], dtype=D)
    target = torch.tensor([1, 0, 0, 1], dtype=D)
    l_f1 = -(math.log(0.9) + math.log(0.7)) / 2
    unweighted_f2 = -(math.log(0.8) + math.log(0.4)) / 2
    for u in (0.0, 0.3, 1.0):
        loss = false_alarm_loss(f_omega, target, u)
        assert float(loss.l_f1) == pytest.approx(l_f1, rel=1e-12)
        assert float(loss.l_f2) == pytest.approx(u * unweighted_f2, rel=1e-12, abs=1e-300)  # u applied once
        assert float(loss.total) == pytest.approx(l_f1 + u * unweighted_f2, rel=1e-12)


def test_false_alarm_loss_from_logits_agrees_and_stays_finite_when_saturated():
    logit = torch.tensor([2.0, -0.5, 1.0], dtype=D)
    target = torch.tensor([1, 0, 0], dtype=D)
    from_probabilities = false_alarm_loss(torch.sigmoid(logit), target, 0.5)
    from_logits = false_alarm_loss(torch.sigmoid(logit), target, 0.5, logit=logit)
    for a, b in zip(from_probabilities, from_logits):
        assert float(a) == pytest.approx(float(b), rel=1e-12)
    # A false alarm with a float32 logit of 40 has f_omega = 1.0 exactly; the logit form keeps -log(1 - f) = 40.
    saturated = torch.tensor([40.0], requires_grad=True)
    loss = false_alarm_loss(torch.sigmoid(saturated), torch.zeros(1), 1.0, logit=saturated)
    assert loss.total.item() == pytest.approx(40.0, rel=1e-6)
    loss.total.backward()
    assert float(saturated.grad) == pytest.approx(1.0, rel=1e-6)


def test_false_alarm_loss_without_false_alarms_or_true_detections():
    f_omega = torch.tensor([0.25, 0.5], dtype=D)
    only_true = false_alarm_loss(f_omega, torch.ones(2), 0.7)
    assert float(only_true.l_f2) == 0.0
    assert float(only_true.l_f1) == pytest.approx(-(math.log(0.25) + math.log(0.5)) / 2, rel=1e-12)
    only_false = false_alarm_loss(f_omega, torch.zeros(2), 0.7)
    assert float(only_false.l_f1) == 0.0
    assert float(only_false.l_f2) == pytest.approx(-0.7 * (math.log(0.75) + math.log(0.5)) / 2, rel=1e-12)


@pytest.mark.parametrize("call, message", [
    (lambda: false_alarm_loss(torch.full((2,), 0.5), torch.ones(2), u=1.5), "u must lie in"),
    (lambda: false_alarm_loss(torch.full((2,), 0.5), torch.ones(3), u=0.5), "target must have the shape"),
    (lambda: affinity_loss(torch.zeros(2), torch.tensor([0.0, 2.0])), r"target values must lie in \[0, 1\]"),
    (lambda: false_alarm_loss(torch.full((2,), 0.5), torch.ones(2), 0.5, logit=torch.zeros(3)), "logit must"),
])
def test_bad_loss_inputs_raise(call, message):
    with pytest.raises(ValueError, match=message):
        call()
