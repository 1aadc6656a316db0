"""Evaluation metrics (docs/method.md §7): 3D class-agnostic instance segmentation, 2D selection masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ilov3splat_ns.evaluation.metrics import (
    MetricsInputError,
    SelectionScores,
    count_scores,
    count_table,
    instance_precision,
    instance_segmentation_scores,
    labels_at_points,
    map_gt_points_to_gaussians,
    mask_iou,
    selection_scores,
)


def hand_case():
    """GT: instance 1 = points 0-9, 2 = 10-19, 3 = 20-24, background 25-34, ignored (-1) 35-39.

    Predictions: instance 1 split into pred 5 (0-5) and pred 6 (6-9); pred 7 = instance 2 plus background 25-29
    (and ignored points 35-39, which must not count); instance 3 missing (noise).
    """
    gt = np.array([1] * 10 + [2] * 10 + [3] * 5 + [0] * 10 + [-1] * 5)
    pred = np.full(40, -1)
    pred[0:6] = 5
    pred[6:10] = 6
    pred[10:20] = 7
    pred[25:30] = 7
    pred[35:40] = 7
    return pred, gt


def test_instance_scores_hand_computed():
    pred, gt = hand_case()
    scores = instance_segmentation_scores(pred, gt)
    np.testing.assert_array_equal(scores.gt_ids, [1, 2, 3])
    # 1: split 6 + 4 → best 6/10. 2: merged with 5 background points → 10/15. 3: missing → 0.
    np.testing.assert_allclose(scores.best_iou, [0.6, 10 / 15, 0.0])
    np.testing.assert_array_equal(scores.matched_pred, [5, 7, -1])
    assert scores.miou == pytest.approx((0.6 + 10 / 15) / 3)
    assert scores.macc == pytest.approx(2 / 3)
    assert scores.min_iou == 0.0  # instance 3 is missing: the worst instance says so, the mean hides it
    # Threshold is strict (IoU > t) and configurable.
    assert instance_segmentation_scores(pred, gt, iou_threshold=0.6).macc == pytest.approx(1 / 3)
    # Same numbers from tensors.
    assert instance_segmentation_scores(torch.from_numpy(pred), torch.from_numpy(gt)).miou == pytest.approx(scores.miou)


def test_prediction_merging_two_gt_instances():
    gt = np.array([1] * 10 + [2] * 30)
    pred = np.zeros(40, dtype=np.int64)  # one prediction covering both
    scores = instance_segmentation_scores(pred, gt)
    np.testing.assert_allclose(scores.best_iou, [10 / 40, 30 / 40])
    np.testing.assert_array_equal(scores.matched_pred, [0, 0])
    assert scores.macc == pytest.approx(0.5)  # 0.25 is not > 0.25


def test_iou_and_overlap_matching_differ():
    # GT 1 (10 points): pred 0 covers 6 of them plus 30 background points (IoU 6 / (10 + 36 − 6)), pred 1 the
    # other 4 exactly (IoU 4/10).
    gt = np.array([1] * 10 + [0] * 30)
    pred = np.array([0] * 6 + [1] * 4 + [0] * 30)
    by_iou = instance_segmentation_scores(pred, gt, match="iou")
    by_overlap = instance_segmentation_scores(pred, gt, match="overlap")
    assert (by_iou.matched_pred[0], by_iou.best_iou[0]) == (1, pytest.approx(0.4))
    assert (by_overlap.matched_pred[0], by_overlap.best_iou[0]) == (0, pytest.approx(6 / 40))


def test_instance_scores_against_a_loop_on_random_labels():
    rng = np.random.default_rng(0)
    gt = rng.integers(-1, 6, size=2000)
    pred = np.where(rng.random(2000) < 0.7, gt * 3 + rng.integers(0, 2, size=2000), rng.integers(-1, 20, size=2000))
    scores = instance_segmentation_scores(pred, gt)
    keep = gt >= 0
    for i, g in enumerate(scores.gt_ids):
        in_g = (gt == g) & keep
        ious = [(in_g & (pred == p)).sum() / (in_g | ((pred == p) & keep)).sum() for p in np.unique(pred[pred >= 0])]
        assert scores.best_iou[i] == pytest.approx(max(ious))


def test_bad_metric_inputs():
    with pytest.raises(MetricsInputError, match="map_gt_points_to_gaussians"):
        instance_segmentation_scores(np.zeros(3), np.zeros(4))
    with pytest.raises(MetricsInputError, match="no GT instance"):
        instance_segmentation_scores(np.zeros(3), np.zeros(3))
    with pytest.raises(MetricsInputError, match="same size"):
        mask_iou(np.zeros((4, 5), bool), np.zeros((5, 4), bool))
    with pytest.raises(MetricsInputError, match="no IoUs"):
        selection_scores([])


def test_map_gt_points_to_gaussians():
    rng = np.random.default_rng(1)
    means = rng.uniform(0, 1, size=(500, 3))
    points = rng.uniform(-0.2, 1.2, size=(300, 3))
    dist = np.linalg.norm(points[:, None] - means[None], axis=-1)
    idx = map_gt_points_to_gaussians(points, torch.from_numpy(means).float())
    np.testing.assert_array_equal(idx, dist.argmin(1))
    cut = 0.05
    idx_cut = map_gt_points_to_gaussians(points, means, max_distance=cut)
    np.testing.assert_array_equal(idx_cut, np.where(dist.min(1) <= cut, dist.argmin(1), -1))
    labels = np.arange(500) % 7
    np.testing.assert_array_equal(labels_at_points(labels, idx_cut), np.where(idx_cut >= 0, labels[idx_cut], -1))


def test_mask_iou_and_selection_scores():
    pred = np.zeros((4, 4), bool)
    gt = np.zeros((4, 4), bool)
    pred[0:2, 0:2] = True  # 4 pixels
    gt[1:3, 1:3] = True  # 4 pixels, 1 in common
    assert mask_iou(pred, gt) == pytest.approx(1 / 7)
    assert mask_iou(gt, gt) == 1.0
    assert mask_iou(np.zeros((4, 4), bool), gt) == 0.0
    assert mask_iou(np.zeros((4, 4), bool), np.zeros((4, 4), bool)) == 1.0
    scene = selection_scores([0.1, 0.3, 0.5, 0.25])
    assert scene == SelectionScores(pytest.approx(0.2875), pytest.approx(0.5), 4)


def fragment_case():
    """GT: instance 1 = points 0-19, 2 = 20-29, background 30-49.

    Predictions: pred 0 = points 0-13 (instance 1 without its fragment, IoU 14/20), pred 1 = points 14-19 (the
    fragment, IoU 6/20 with instance 1), pred 2 = instance 2 exactly, pred 3 = the background points (the table),
    pred 4 = a floater on no GT point.
    """
    gt = np.array([1] * 20 + [2] * 10 + [0] * 20)
    pred = np.full(50, -1)
    pred[0:14] = 0
    pred[14:20] = 1
    pred[20:30] = 2
    pred[30:50] = 3
    return pred, gt, np.array([0, 1, 2, 3, 4])


def test_instance_precision_counts_fragments_and_floaters():
    pred, gt, ids = fragment_case()
    result = instance_precision(pred, gt, ids, iou_thresholds=(0.25, 0.5))
    # pred 3 lies on background only: not scored. Scored: 0, 1, 2, 4. Matched at both thresholds: 0 (14/20 > 0.5)
    # and 2 (1.0); the fragment 1 (6/20 = 0.3 > 0.25) loses instance 1 to pred 0 (greedy by IoU), the floater 4
    # matches nothing.
    assert result.background == (3,)
    assert result.num_scored == 4
    assert result.precision == (pytest.approx(2 / 4), pytest.approx(2 / 4))
    assert result.unmatched == ((1, 4), (1, 4))
    # Without pred 0 the fragment is instance 1's best match at 0.25 (0.3 > 0.25) but not at 0.5.
    pred_no_parent = np.where(pred == 0, -1, pred)
    result = instance_precision(pred_no_parent, gt, [1, 2, 3], iou_thresholds=(0.25, 0.5))
    assert result.precision == (1.0, pytest.approx(1 / 2))
    assert result.unmatched == ((), (1,))
    # Thresholds are strict: a 0.3 IoU does not pass 0.3.
    assert instance_precision(pred_no_parent, gt, [1, 2, 3], iou_thresholds=(0.3,)).precision == (pytest.approx(0.5),)


def test_instance_precision_background_share_and_bad_ids():
    pred, gt, ids = fragment_case()
    # Pred 2 grows onto 12 background points: 10 of its points are GT 2, 12 background (share 12/22).
    pred = pred.copy()
    pred[30:42] = 2
    result = instance_precision(pred, gt, ids)
    assert 2 in result.background
    assert 2 not in instance_precision(pred, gt, ids, background_share=0.6).background
    with pytest.raises(MetricsInputError, match="predicted_ids"):
        instance_precision(pred, gt, [0, 1])


def test_instance_precision_against_a_loop_on_random_labels():
    rng = np.random.default_rng(3)
    gt = rng.integers(-1, 6, size=3000)
    pred = np.where(rng.random(3000) < 0.6, gt * 2 + rng.integers(0, 2, size=3000), rng.integers(-1, 14, size=3000))
    ids = np.arange(16)
    for t in (0.1, 0.25, 0.5):
        result = instance_precision(pred, gt, ids, iou_thresholds=(t,))
        keep = gt >= 0
        ious = {}
        for p in np.unique(pred[keep & (pred >= 0)]):
            for g in np.unique(gt[gt > 0]):
                inter = ((pred == p) & (gt == g)).sum()
                if inter:
                    ious[(g, p)] = inter / (((pred == p) & keep) | (gt == g)).sum()
        background = [p for p in ids if ((pred == p) & keep).sum() and ((pred == p) & (gt == 0)).sum()
                      > 0.5 * ((pred == p) & keep).sum()]  # fmt: skip
        taken_g, taken_p = set(), set()
        for (g, p), iou in sorted(ious.items(), key=lambda kv: -kv[1]):
            if iou > t and g not in taken_g and p not in taken_p and p not in background:
                taken_g.add(g)
                taken_p.add(p)
        assert result.background == tuple(background)
        assert result.precision[0] == pytest.approx(len(taken_p) / (len(ids) - len(background)))


def test_count_scores():
    scores = count_scores({"green box": 3, "red ball": 2, "table": 1, "banana": 0},
                          {"green box": 2, "red ball": 2, "banana": 0, "cup": 1})  # fmt: skip
    assert scores.categories == ("green box", "red ball", "banana")  # "cup" was not queried, "table" has no truth
    assert scores.error == (1, 0, 0)
    assert scores.right == pytest.approx(2 / 3)
    assert scores.mean_abs_error == pytest.approx(1 / 3)
    assert count_table(scores)["green box"] == {"predicted": 3, "gt": 2, "error": 1}
    with pytest.raises(MetricsInputError, match="no category"):
        count_scores({"a": 1}, {"b": 1})
