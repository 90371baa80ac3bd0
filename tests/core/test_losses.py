"""Weighted cross-entropy, Lovász-softmax and the occupancy loss against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from vogs_cp_core.losses import (
    REFERENCE_CLASS_WEIGHTS,
    lovasz_softmax,
    occupancy_loss,
    weighted_cross_entropy,
)


def _one_hot(pred_labels: list[int], num_channels: int) -> torch.Tensor:
    """labels 1..C -> hard probabilities [N, C] (label k + 1 is channel k)."""
    return torch.nn.functional.one_hot(torch.tensor(pred_labels) - 1, num_channels).double()


def _jaccard(pred: torch.Tensor, gt: torch.Tensor, label: int) -> float:
    inter = ((pred == label) & (gt == label)).sum().item()
    union = ((pred == label) | (gt == label)).sum().item()
    return inter / union


def test_reference_class_weights():
    assert len(REFERENCE_CLASS_WEIGHTS) == 13
    assert REFERENCE_CLASS_WEIGHTS[-1] == 0.5  # empty
    assert REFERENCE_CLASS_WEIGHTS[0] == 1.0117 and REFERENCE_CLASS_WEIGHTS[-2] == 1.3744


def test_lovasz_equals_one_minus_jaccard_for_a_hard_binary_prediction():
    gt = torch.tensor([1, 1, 1, 2, 2])
    pred = [1, 2, 1, 2, 1]
    probs = _one_hot(pred, 2)
    # class 1: intersection {0, 2}, union {0, 1, 2, 4} -> J 1/2; class 2: {3} over {1, 3, 4} -> J 1/3
    assert lovasz_softmax(probs, gt, classes=[1]).item() == pytest.approx(1 - 1 / 2)
    assert lovasz_softmax(probs, gt, classes=[2]).item() == pytest.approx(1 - 1 / 3)
    assert lovasz_softmax(probs, gt).item() == pytest.approx(((1 - 1 / 2) + (1 - 1 / 3)) / 2)


def test_lovasz_equals_mean_jaccard_loss_on_random_hard_predictions():
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        n = int(torch.randint(5, 60, (1,), generator=gen))
        gt = torch.randint(1, 4, (n,), generator=gen)
        pred = torch.randint(1, 4, (n,), generator=gen)
        present = torch.unique(gt).tolist()
        expected = sum(1 - _jaccard(pred, gt, c) for c in present) / len(present)
        assert lovasz_softmax(_one_hot(pred.tolist(), 3), gt).item() == pytest.approx(expected)


def test_lovasz_hand_computed_soft_values_and_perfect_prediction():
    # one element of class 1 with p = 0.7: the error 0.3 sorted first, with Jaccard gradient 1
    probs = torch.tensor([[0.7, 0.3]], dtype=torch.float64)
    assert lovasz_softmax(probs, torch.tensor([1])).item() == pytest.approx(0.3)
    # "all" also averages the absent class 2: its error 0.3 on an empty foreground has gradient 1
    assert lovasz_softmax(probs, torch.tensor([1]), classes="all").item() == pytest.approx(0.3)
    gt = torch.tensor([1, 2, 3, 3])
    assert lovasz_softmax(_one_hot(gt.tolist(), 3), gt).item() == 0.0


def test_lovasz_ignores_the_unknown_label_and_has_a_gradient():
    gt = torch.tensor([1, 1, 2, 0, 0])
    probs = torch.tensor([[0.9, 0.1], [0.4, 0.6], [0.2, 0.8], [0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    probs.requires_grad_(True)
    loss = lovasz_softmax(probs, gt)
    assert loss.item() == pytest.approx(lovasz_softmax(probs[:3].detach(), gt[:3]).item())
    loss.backward()
    assert torch.all(probs.grad[3:] == 0) and probs.grad[:3].abs().sum() > 0
    # nothing left to score gives 0, not NaN
    assert lovasz_softmax(probs, torch.zeros(5, dtype=torch.long)).item() == 0.0


def test_weighted_cross_entropy_applies_the_class_weights():
    logits = torch.tensor([[2.0, 0.0], [0.0, 0.0], [0.0, 5.0]], dtype=torch.float64)
    labels = torch.tensor([1, 2, 0])  # the third is unknown and dropped
    ce_a, ce_b = math.log(1 + math.exp(-2)), math.log(2)
    weighted = weighted_cross_entropy(logits, labels, class_weights=(1.0, 3.0))
    assert weighted.item() == pytest.approx((1.0 * ce_a + 3.0 * ce_b) / 4.0)
    plain = weighted_cross_entropy(logits, labels, class_weights=None)
    assert plain.item() == pytest.approx((ce_a + ce_b) / 2)
    # a weighted mean: scaling all weights changes nothing (the reference's renormalisation cancels)
    assert weighted_cross_entropy(logits, labels, class_weights=(2.0, 6.0)).item() == pytest.approx(
        weighted.item()
    )


def test_weighted_cross_entropy_errors_name_the_problem():
    logits = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="class_weights must hold 3 values"):
        weighted_cross_entropy(logits, torch.tensor([1, 2]), class_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match=r"label 4 is neither ignored \(0,\) nor in 1..3"):
        weighted_cross_entropy(logits, torch.tensor([1, 4]), class_weights=None)
    with pytest.raises(TypeError, match="integer labels"):
        weighted_cross_entropy(logits, torch.tensor([1.0, 2.0]), class_weights=None)
    assert weighted_cross_entropy(logits, torch.tensor([0, 0]), class_weights=None).item() == 0.0


def _random_case(seed: int, shape=(4, 3, 2)) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(*shape, 13, generator=gen, dtype=torch.float64)
    gt = torch.randint(0, 14, shape, generator=gen)
    return logits, gt


def test_occupancy_loss_is_ten_ce_plus_lovasz_with_labels_on_channels():
    logits, gt = _random_case(1)
    flat, labels = logits.reshape(-1, 13), gt.reshape(-1)
    ce = weighted_cross_entropy(flat, labels)
    lov = lovasz_softmax(flat.softmax(-1), labels)
    assert occupancy_loss(logits, gt).item() == pytest.approx(10.0 * ce.item() + lov.item())
    custom = occupancy_loss(logits, gt, ce_weight=2.0, lovasz_weight=0.5, class_weights=None)
    assert custom.item() == pytest.approx(
        2.0 * weighted_cross_entropy(flat, labels, class_weights=None).item() + 0.5 * lov.item()
    )
    # label k + 1 is channel k: a confident, correct prediction has a loss near 0
    perfect = torch.nn.functional.one_hot((gt.clamp_min(1) - 1), 13).double() * 50.0
    assert occupancy_loss(perfect, gt).item() == pytest.approx(0.0, abs=1e-12)


def test_occupancy_loss_batched_and_unknown_voxels_get_no_gradient():
    logits, gt = _random_case(2, shape=(2, 4, 3, 2))
    logits.requires_grad_(True)
    loss = occupancy_loss(logits, gt)
    loss.backward()
    assert torch.all(logits.grad[gt == 0] == 0)
    assert logits.grad[gt != 0].abs().sum() > 0
    # the batch is scored as one set of voxels
    assert loss.item() == pytest.approx(
        occupancy_loss(logits.detach().reshape(8, 3, 2, 13), gt.reshape(8, 3, 2)).item()
    )


def test_occupancy_loss_extra_lovasz_ignore_drops_empty_from_lovasz_only():
    logits, gt = _random_case(3)
    flat, labels = logits.reshape(-1, 13), gt.reshape(-1)
    ce = weighted_cross_entropy(flat, labels).item()
    lov_no_empty = lovasz_softmax(flat.softmax(-1), labels, ignore=(0, 13)).item()
    loss = occupancy_loss(logits, gt, lovasz_extra_ignore=(13,)).item()
    assert loss == pytest.approx(10.0 * ce + lov_no_empty)


def test_occupancy_loss_rejects_mismatched_shapes():
    logits, gt = _random_case(4)
    with pytest.raises(ValueError, match=r"logits must be \[..., X, Y, Z, 13\] over gt_labels"):
        occupancy_loss(logits[..., :12], gt)
    with pytest.raises(ValueError, match="got \\[4, 3, 2, 13\\] and \\[4, 3, 1\\]"):
        occupancy_loss(logits, gt[..., :1])
