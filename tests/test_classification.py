"""The ROC AUC logged per validation epoch (val/f_omega_auc, val/score_auc, val/f_rho_auc) against exact
enumeration of all positive-negative pairs."""

import itertools
import math

import pytest
import torch

from nebp_lightning.eval.classification import roc_auc


def enumerated_auc(score, target):
    pos = [s for s, t in zip(score, target) if t]
    neg = [s for s, t in zip(score, target) if not t]
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


@pytest.mark.parametrize("n,levels", [(7, 3), (60, 5), (400, 1000)])
def test_roc_auc_equals_the_probability_that_a_positive_outscores_a_negative(n, levels):
    g = torch.Generator().manual_seed(n)
    score = torch.randint(0, levels, (n,), generator=g).double() / levels  # few levels: many ties
    target = (torch.rand(n, generator=g) < 0.3).long()
    assert roc_auc(score, target) == pytest.approx(enumerated_auc(score.tolist(), target.tolist()), abs=1e-12)


def test_roc_auc_of_a_perfect_a_reversed_and_a_one_class_score():
    target = torch.tensor([0, 0, 1, 1])
    assert roc_auc(torch.tensor([0.1, 0.2, 0.8, 0.9]), target) == 1.0
    assert roc_auc(torch.tensor([0.9, 0.8, 0.2, 0.1]), target) == 0.0
    assert roc_auc(torch.tensor([0.5, 0.5, 0.5, 0.5]), target) == 0.5
    assert math.isnan(roc_auc(torch.tensor([0.1, 0.2]), torch.tensor([1, 1])))
    with pytest.raises(ValueError, match="score has 3 values, target 2"):
        roc_auc(torch.zeros(3), torch.zeros(2))
