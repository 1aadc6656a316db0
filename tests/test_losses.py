"""Semantic losses against hand-computed values (docs/method.md §3-5)."""

from __future__ import annotations

import pytest
import torch

from ilov3splat_ns.losses import (
    LossInputError,
    SemanticLossSchedule,
    SemanticScheduleError,
    dino_loss,
    instance_contrastive_loss,
    language_huber_loss,
)

# ---------------------------------------------------------------------------------------------------------------
# Language Huber loss
# ---------------------------------------------------------------------------------------------------------------


def _huber_example() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    # delta = 1.25. Residuals (pred - target):
    #   pixel 0: ( 0.5, -2.0) -> 0.5*0.5^2 = 0.125 (below delta); 1.25*(2.0 - 0.625) = 1.71875 (above) -> 1.84375
    #   pixel 1: ( 1.0,  0.0) -> 0.5*1.0^2 = 0.5;                 0                          -> 0.5
    #   pixel 2: invalid, residual 100 -> ignored
    # mean over valid pixels = (1.84375 + 0.5) / 2 = 1.171875
    target = torch.tensor([[1.0, 1.0], [0.0, 3.0], [0.0, 0.0]])
    pred = torch.tensor([[1.5, -1.0], [1.0, 3.0], [100.0, 0.0]], requires_grad=True)
    valid = torch.tensor([True, True, False])
    return pred, target, valid


def test_huber_hand_value_below_and_above_delta():
    pred, target, valid = _huber_example()
    loss = language_huber_loss(pred, target, valid, delta=1.25)
    assert loss.item() == pytest.approx(1.171875, abs=1e-6)


def test_huber_single_residuals():
    target = torch.zeros(1, 1)
    valid = torch.ones(1, dtype=torch.bool)
    # below delta: 0.5 * 0.3^2 = 0.045; above: 1.25 * (3 - 0.625) = 2.96875; exactly at delta both give 0.78125
    for residual, expected in [(0.3, 0.045), (-3.0, 2.96875), (1.25, 0.78125)]:
        loss = language_huber_loss(torch.tensor([[residual]]), target, valid, delta=1.25)
        assert loss.item() == pytest.approx(expected, abs=1e-6)


def test_huber_gradient_is_clipped_above_delta():
    # d/dx Huber = x below delta, delta*sign(x) above; mean over the 2 valid pixels divides by 2.
    pred, target, valid = _huber_example()
    language_huber_loss(pred, target, valid, delta=1.25).backward()
    expected = torch.tensor([[0.5, -1.25], [1.0, 0.0], [0.0, 0.0]]) / 2
    torch.testing.assert_close(pred.grad, expected)


def test_huber_ignores_invalid_pixels():
    pred, target, valid = _huber_example()
    before = language_huber_loss(pred, target, valid).item()
    pred2 = pred.detach().clone()
    pred2[2] = torch.tensor([-7.0, 42.0])
    target2 = target.clone()
    target2[2] = float("nan")  # even a NaN target on an invalid pixel must not leak
    after = language_huber_loss(pred2, target2, valid).item()
    assert after == before


def test_huber_no_valid_pixel_is_zero_with_graph():
    pred = torch.randn(4, 3, requires_grad=True)
    loss = language_huber_loss(pred, torch.randn(4, 3), torch.zeros(4, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(pred.grad, torch.zeros(4, 3))


def test_huber_rejects_bad_shapes():
    with pytest.raises(LossInputError, match=r"`target` shape \(3, 4\) != `pred` shape \(3, 2\)"):
        language_huber_loss(torch.zeros(3, 2), torch.zeros(3, 4), torch.ones(3, dtype=torch.bool))
    with pytest.raises(LossInputError, match="bool"):
        language_huber_loss(torch.zeros(3, 2), torch.zeros(3, 2), torch.ones(3))


# ---------------------------------------------------------------------------------------------------------------
# Instance contrastive loss
# ---------------------------------------------------------------------------------------------------------------


def _two_mask_example() -> tuple[torch.Tensor, torch.Tensor]:
    # Di = 2. Mask ids 3 and 7 (non-contiguous on purpose), one unmasked pixel (-1) far away.
    #   mask 3: (0,0), (1,0)               -> r_3 = (0.5, 0);   sq dists 0.25, 0.25     -> mean 0.25
    #   mask 7: (0.5,0.5), (0.5,1), (0.5,0) -> r_7 = (0.5, 0.5); sq dists 0, 0.25, 0.25 -> mean 1/6
    #   L_pos (paper) = 0.25 + 1/6 = 5/12
    #   ||r_3 - r_7||^2 = 0.25 -> ReLU(1 - 0.25) = 0.75 per ordered pair, 2 ordered pairs -> L_neg = 1.5
    #   total = 5/12 + 0.1 * 1.5
    features = torch.tensor(
        [[0.0, 0.0], [1.0, 0.0], [0.5, 0.5], [0.5, 1.0], [0.5, 0.0], [9.0, -9.0]], requires_grad=True
    )
    ids = torch.tensor([3, 3, 7, 7, 7, -1])
    return features, ids


def test_contrastive_hand_value_paper():
    features, ids = _two_mask_example()
    terms = instance_contrastive_loss(features, ids, gamma=1.0, neg_weight=0.1, reduction="paper")
    assert terms.positive.item() == pytest.approx(5 / 12, abs=1e-6)
    assert terms.negative.item() == pytest.approx(1.5, abs=1e-6)
    assert terms.total.item() == pytest.approx(5 / 12 + 0.15, abs=1e-6)


def test_contrastive_hand_value_mean():
    # mean over 2 masks: 5/24; mean over 2 ordered pairs: 0.75
    features, ids = _two_mask_example()
    terms = instance_contrastive_loss(features, ids, gamma=1.0, neg_weight=1.0, reduction="mean")
    assert terms.positive.item() == pytest.approx(5 / 24, abs=1e-6)
    assert terms.negative.item() == pytest.approx(0.75, abs=1e-6)
    assert terms.total.item() == pytest.approx(5 / 24 + 0.75, abs=1e-6)


def test_contrastive_third_far_mask_changes_only_the_means():
    # Add mask 11 with a single pixel at (5,5): spread 0, squared distance to r_3 is 45.25 and to r_7 is 40.5,
    # both > gamma, so the paper sums are unchanged; means become (5/12)/3 and 1.5 / 6 ordered pairs.
    features, ids = _two_mask_example()
    features = torch.cat([features.detach(), torch.tensor([[5.0, 5.0]])])
    ids = torch.cat([ids, torch.tensor([11])])
    paper = instance_contrastive_loss(features, ids, reduction="paper")
    mean = instance_contrastive_loss(features, ids, reduction="mean")
    assert paper.positive.item() == pytest.approx(5 / 12, abs=1e-6)
    assert paper.negative.item() == pytest.approx(1.5, abs=1e-6)
    assert mean.positive.item() == pytest.approx(5 / 36, abs=1e-6)
    assert mean.negative.item() == pytest.approx(0.25, abs=1e-6)


def test_contrastive_gamma_margin():
    # gamma = 0.2 < 0.25 = ||r_3 - r_7||^2: the hinge is inactive.
    features, ids = _two_mask_example()
    assert instance_contrastive_loss(features, ids, gamma=0.2).negative.item() == 0.0
    # gamma = 2: 2 * (2 - 0.25) = 3.5
    assert instance_contrastive_loss(features, ids, gamma=2.0).negative.item() == pytest.approx(3.5, abs=1e-6)


def test_contrastive_ignores_unmasked_pixels():
    features, ids = _two_mask_example()
    before = instance_contrastive_loss(features, ids).total.item()
    moved = features.detach().clone()
    moved[5] = torch.tensor([-3.0, 0.4])  # the -1 pixel, now right between the prototypes
    assert instance_contrastive_loss(moved, ids).total.item() == before


def test_contrastive_gradients_hand_value():
    # L_neg = 2 * (1 - ||r_3 - r_7||^2): dL_neg/dr_3 = -4 (r_3 - r_7) = -4 * (0, -0.5) = (0, 2); per pixel of
    # mask 3 divide by |M_3| = 2 -> (0, 1); mask 7: -(0, 2)/3. dL_pos/dF(p) = (2/|M_k|)(F(p) - r_k) (the
    # prototype term vanishes because the residuals of a mask sum to zero).
    features, ids = _two_mask_example()
    terms = instance_contrastive_loss(features, ids, reduction="paper")
    (grad_neg,) = torch.autograd.grad(terms.negative, features, retain_graph=True)
    (grad_pos,) = torch.autograd.grad(terms.positive, features)
    expected_neg = torch.tensor([[0, 1], [0, 1], [0, -2 / 3], [0, -2 / 3], [0, -2 / 3], [0, 0]], dtype=torch.float)
    torch.testing.assert_close(grad_neg, expected_neg)
    expected_pos = torch.tensor([[-0.5, 0], [0.5, 0], [0, 0], [0, 1 / 3], [0, -1 / 3], [0, 0]], dtype=torch.float)
    torch.testing.assert_close(grad_pos, expected_pos)


def test_contrastive_sgd_step_pulls_pixels_and_pushes_prototypes():
    features, ids = _two_mask_example()
    terms = instance_contrastive_loss(features, ids)
    (grad_pos,) = torch.autograd.grad(terms.positive, features, retain_graph=True)
    (grad_neg,) = torch.autograd.grad(terms.negative, features)
    lr = 0.1

    pulled = (features - lr * grad_pos).detach()
    # Each pixel moves (1 - 2 lr/|M_k|) of the way: L_pos shrinks by that factor squared per mask:
    # 0.25 * 0.9^2 + (1/6) * (1 - 0.2/3)^2
    after_pos = instance_contrastive_loss(pulled, ids).positive.item()
    assert after_pos == pytest.approx(0.25 * 0.81 + (1 / 6) * (1 - 0.2 / 3) ** 2, abs=1e-6)
    assert after_pos < terms.positive.item()

    pushed = (features - lr * grad_neg).detach()
    r3, r7 = pushed[:2].mean(0), pushed[2:5].mean(0)
    # Every pixel of mask 3 moves by -lr*(0, 1), so r_3 by (0, -0.1); mask 7's by +lr*(0, 2/3), so r_7 by
    # (0, 1/15): the distance grows 0.5 -> 2/3 and L_neg drops to 2 * (1 - 4/9) = 10/9.
    assert (r3 - r7).norm().item() == pytest.approx(2 / 3, abs=1e-6)
    assert instance_contrastive_loss(pushed, ids).negative.item() == pytest.approx(10 / 9, abs=1e-6)


def test_contrastive_masks_absent_from_subsample_are_skipped():
    # A view with masks 0..4, but the pixel subsample only hit masks 1 and 4: the means divide by 2 masks and
    # 2 ordered pairs, i.e. the result equals the two-mask example with ids relabelled.
    features, ids = _two_mask_example()
    relabelled = torch.where(ids == 3, 1, torch.where(ids == 7, 4, ids))
    terms = instance_contrastive_loss(features, relabelled, reduction="mean")
    assert terms.positive.item() == pytest.approx(5 / 24, abs=1e-6)
    assert terms.negative.item() == pytest.approx(0.75, abs=1e-6)


def test_contrastive_single_mask_and_no_mask():
    features = torch.tensor([[0.0, 0.0], [2.0, 0.0], [1.0, 1.0]], requires_grad=True)
    one = instance_contrastive_loss(features, torch.tensor([0, 0, -1]), reduction="mean")
    assert one.positive.item() == pytest.approx(1.0)  # r = (1, 0), sq dists 1, 1
    assert one.negative.item() == 0.0  # no pair

    none = instance_contrastive_loss(features, torch.full((3,), -1), reduction="mean")
    assert none.total.item() == 0.0
    none.total.backward()
    assert torch.equal(features.grad, torch.zeros(3, 2))


def _contrastive_reference(features, ids, gamma, neg_weight, reduction):
    """Loop-over-masks reference implementation, written straight from the formula."""
    masks = [k for k in sorted(set(ids.tolist())) if k >= 0]
    prototypes, spreads = [], []
    for k in masks:
        f = features[ids == k]
        r = f.mean(0)
        prototypes.append(r)
        spreads.append(((f - r) ** 2).sum(-1).mean())
    hinges = [
        torch.relu(gamma - ((prototypes[a] - prototypes[b]) ** 2).sum())
        for a in range(len(masks))
        for b in range(len(masks))
        if a != b
    ]
    reduce = torch.mean if reduction == "mean" else torch.sum
    positive = reduce(torch.stack(spreads))
    negative = reduce(torch.stack(hinges))
    return positive + neg_weight * negative, positive, negative


@pytest.mark.parametrize("reduction", ["paper", "mean"])
def test_contrastive_matches_loop_reference(reduction):
    generator = torch.Generator().manual_seed(0)
    features = 0.4 * torch.randn(500, 8, generator=generator, dtype=torch.float64)
    ids = torch.randint(-1, 12, (500,), generator=generator) * 5  # sparse ids, -5 counts as "no mask"
    ids[ids < 0] = -1
    features.requires_grad_(True)
    got = instance_contrastive_loss(features, ids, gamma=1.0, neg_weight=0.1, reduction=reduction)
    want = _contrastive_reference(features, ids, 1.0, 0.1, reduction)
    assert want[2].item() > 0  # the hinge is actually exercised
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)
    (grad_got,) = torch.autograd.grad(got.total, features)
    (grad_want,) = torch.autograd.grad(want[0], features)
    torch.testing.assert_close(grad_got, grad_want)


def test_contrastive_rejects_bad_input():
    with pytest.raises(LossInputError, match="mask_ids"):
        instance_contrastive_loss(torch.zeros(4, 8), torch.zeros(3, dtype=torch.int64))
    with pytest.raises(LossInputError, match="integer"):
        instance_contrastive_loss(torch.zeros(4, 8), torch.zeros(4))
    with pytest.raises(LossInputError, match="reduction"):
        instance_contrastive_loss(torch.zeros(4, 8), torch.zeros(4, dtype=torch.int64), reduction="sum")


# ---------------------------------------------------------------------------------------------------------------
# DINO loss
# ---------------------------------------------------------------------------------------------------------------


def test_dino_loss_hand_value_and_valid():
    pred = torch.tensor([[1.0, 2.0], [0.0, 0.0], [5.0, 5.0]], requires_grad=True)
    target = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    # all pixels: (1 + 4 + 1 + 1 + 25 + 25) / 6 = 57/6
    assert dino_loss(pred, target).item() == pytest.approx(57 / 6)
    # first two only: (1 + 4 + 1 + 1) / 4 = 7/4
    valid = torch.tensor([True, True, False])
    assert dino_loss(pred, target, valid).item() == pytest.approx(7 / 4)
    empty = dino_loss(pred, target, torch.zeros(3, dtype=torch.bool))
    assert empty.item() == 0.0
    empty.backward()
    assert torch.equal(pred.grad, torch.zeros(3, 2))


# ---------------------------------------------------------------------------------------------------------------
# Schedule
# ---------------------------------------------------------------------------------------------------------------


def test_schedule_ramp():
    schedule = SemanticLossSchedule(start_step=10_000, ramp_steps=2_000)
    assert schedule.factor(0) == 0.0
    assert schedule.factor(9_999) == 0.0
    assert not schedule.active(9_999) and schedule.active(10_000)
    assert schedule.factor(10_000) == pytest.approx(1 / 2_000)
    assert schedule.factor(10_999) == pytest.approx(0.5)
    assert schedule.factor(11_999) == 1.0
    assert schedule.factor(30_000) == 1.0


def test_schedule_no_ramp_and_validation():
    schedule = SemanticLossSchedule(start_step=5, ramp_steps=0)
    assert [schedule.factor(s) for s in (0, 4, 5, 6)] == [0.0, 0.0, 1.0, 1.0]
    with pytest.raises(SemanticScheduleError, match="must be >= 0"):
        SemanticLossSchedule(start_step=0, ramp_steps=-1)
