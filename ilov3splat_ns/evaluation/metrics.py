"""Evaluation metrics of docs/method.md §7 (protocols written out in docs/instances.md).

3D, class-agnostic instance segmentation on points (ScanNet): GT points take the label of their nearest Gaussian;
each GT instance is matched to one predicted instance; mIoU = mean best IoU over GT instances, mAcc@0.25 = fraction
of GT instances with IoU > 0.25.

Fragments, which the best-match mIoU cannot see: predicted-instance precision at an IoU threshold (each
prediction matched one-to-one to a GT instance; a fragment beside its object's own match is unmatched), the worst
GT instance's IoU, and the count of instances each category's text query answers against the ground truth.

2D, 3D object selection (LERF-OVS): one binary mask IoU per (frame, category) pair; mIoU and mAcc@0.25 over the
pairs of a scene, then the mean of the scene values.

All scores are fractions in [0, 1] (the paper prints them × 100).
"""

from __future__ import annotations

from typing import Dict, Literal, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
from torch import Tensor

from ilov3splat_ns.errors import Ilov3SplatError

ArrayLike = Union[Tensor, np.ndarray]


class MetricsInputError(Ilov3SplatError):
    """A metric received arrays of the wrong shape, or nothing to score."""


def _np(array: ArrayLike, dtype=None) -> np.ndarray:
    if isinstance(array, Tensor):
        array = array.detach().cpu().numpy()
    return np.asarray(array) if dtype is None else np.asarray(array, dtype=dtype)


# ----------------------------------------------------------------------------------------------------------------
# 3D instance segmentation


class InstanceScores(NamedTuple):
    """Output of :func:`instance_segmentation_scores`; G = number of GT instances."""

    gt_ids: np.ndarray
    """[G] GT instance ids (> 0), sorted."""
    best_iou: np.ndarray
    """[G] IoU of each GT instance with its matched prediction (0 when no prediction overlaps it)."""
    matched_pred: np.ndarray
    """[G] matched predicted instance id, -1 when none overlaps."""
    miou: float
    """Mean of best_iou."""
    macc: float
    """Fraction of GT instances with best_iou > iou_threshold (mAcc@0.25 by default)."""
    min_iou: float
    """The worst GT instance's best_iou (what a fragmented or merged object scores; the mean hides it)."""


class _Overlaps(NamedTuple):
    """Every (GT instance, predicted instance) pair with common evaluated points."""

    gt_ids: np.ndarray
    """[G] GT instance ids (> 0), sorted."""
    pred_ids: np.ndarray
    """[P] predicted ids (>= 0) present at evaluated points, sorted."""
    gt_index: np.ndarray
    """[E] index into gt_ids of each pair."""
    pred_index: np.ndarray
    """[E] index into pred_ids of each pair."""
    intersection: np.ndarray
    """[E] common points."""
    iou: np.ndarray
    """[E] IoU in evaluated points."""
    pred_background: np.ndarray
    """[P] evaluated points of each prediction that are GT background (id 0)."""
    pred_size: np.ndarray
    """[P] evaluated points of each prediction."""


def _overlaps(pred_labels_at_gt: ArrayLike, gt_instance: ArrayLike) -> _Overlaps:
    """The pairs of instance_segmentation_scores' protocol (points with GT id < 0 ignored, id 0 evaluated)."""
    pred = _np(pred_labels_at_gt, np.int64).reshape(-1)
    gt = _np(gt_instance, np.int64).reshape(-1)
    if pred.shape != gt.shape:
        raise MetricsInputError(
            f"`pred_labels_at_gt` {pred.shape} and `gt_instance` {gt.shape} must both be [M]; map the "
            f"predictions to the GT points first (map_gt_points_to_gaussians)."
        )
    evaluated = gt >= 0
    pred, gt = pred[evaluated], gt[evaluated]
    gt_ids, gt_index = np.unique(gt[gt > 0], return_inverse=True)
    if gt_ids.shape[0] == 0:
        raise MetricsInputError("no GT instance (every id ≤ 0); nothing to score.")
    pred_ids, pred_index = np.unique(pred[pred >= 0], return_inverse=True)
    gt_size = np.bincount(gt_index.reshape(-1), minlength=gt_ids.shape[0])
    pred_size = np.bincount(pred_index.reshape(-1), minlength=pred_ids.shape[0])
    pred_background = np.bincount(np.searchsorted(pred_ids, pred[(gt == 0) & (pred >= 0)]),
                                  minlength=pred_ids.shape[0])  # fmt: skip
    both = (gt > 0) & (pred >= 0)
    g = np.searchsorted(gt_ids, gt[both])
    p = np.searchsorted(pred_ids, pred[both])
    pair, intersection = np.unique(g * max(pred_ids.shape[0], 1) + p, return_counts=True)
    g_pair, p_pair = np.divmod(pair, max(pred_ids.shape[0], 1))
    iou = intersection / (gt_size[g_pair] + pred_size[p_pair] - intersection)
    return _Overlaps(gt_ids, pred_ids, g_pair, p_pair, intersection, iou, pred_background, pred_size)


def instance_segmentation_scores(
    pred_labels_at_gt: ArrayLike,
    gt_instance: ArrayLike,
    iou_threshold: float = 0.25,
    match: Literal["iou", "overlap"] = "iou",
) -> InstanceScores:
    """Class-agnostic instance segmentation scores on the GT points.

    Evaluated points: all with ``gt_instance >= 0``. Points with id 0 (background, e.g. ScanNet wall / floor /
    ceiling / unannotated mapped to 0 by the loader) are no GT instance, so they are not scored, but they stay in
    the evaluated set: a prediction that spills onto them is larger, and its IoU lower. Points with a negative
    id are ignored entirely. IoU = |P ∩ G| / |P ∪ G| counted in evaluated points.

    Matching: each GT instance takes the predicted instance with the highest IoU (``match="iou"``, the default, the
    "best IoU" of docs/method.md), or the one with the most common points (``match="overlap"``; ties by IoU). Several
    GT instances may match the same prediction (a merged prediction scores low on each).

    Args:
        pred_labels_at_gt: [M] predicted instance id at each GT point (-1 = noise / no Gaussian).
        gt_instance: [M] GT instance id (0 background, < 0 ignored).
        iou_threshold: the mAcc threshold (strict: IoU > threshold).
        match: "iou" or "overlap".
    """
    if match not in ("iou", "overlap"):
        raise MetricsInputError(f"`match` must be 'iou' or 'overlap', got {match!r}.")
    pairs = _overlaps(pred_labels_at_gt, gt_instance)
    gt_ids, pred_ids = pairs.gt_ids, pairs.pred_ids
    g_pair, p_pair, intersection, iou = pairs.gt_index, pairs.pred_index, pairs.intersection, pairs.iou

    best_iou = np.zeros(gt_ids.shape[0], np.float64)
    matched = np.full(gt_ids.shape[0], -1, np.int64)
    if iou.shape[0]:
        # Best pair per GT instance: sort by (gt, key, iou) and take each gt's last row.
        primary = iou if match == "iou" else intersection.astype(np.float64)
        order = np.lexsort((iou, primary, g_pair))
        last = np.flatnonzero(np.r_[g_pair[order][1:] != g_pair[order][:-1], True])
        chosen = order[last]
        best_iou[g_pair[chosen]] = iou[chosen]
        matched[g_pair[chosen]] = pred_ids[p_pair[chosen]]
    return InstanceScores(
        gt_ids=gt_ids,
        best_iou=best_iou,
        matched_pred=matched,
        miou=float(best_iou.mean()),
        macc=float((best_iou > iou_threshold).mean()),
        min_iou=float(best_iou.min()),
    )


class InstancePrecision(NamedTuple):
    """Output of :func:`instance_precision`, one entry per IoU threshold."""

    iou_thresholds: Tuple[float, ...]
    """The thresholds (a match needs IoU > threshold)."""
    precision: Tuple[float, ...]
    """Matched share of the scored predictions at each threshold (1.0 when none is scored)."""
    unmatched: Tuple[Tuple[int, ...], ...]
    """Ids of the scored predictions that match no GT instance, at each threshold."""
    num_scored: int
    """Predictions scored: all but the background ones."""
    background: Tuple[int, ...]
    """Ids of the predictions that lie mostly on GT background (the table, uncategorised clutter): not scored."""


def instance_precision(
    pred_labels_at_gt: ArrayLike,
    gt_instance: ArrayLike,
    predicted_ids: ArrayLike,
    iou_thresholds: Sequence[float] = (0.25, 0.5),
    background_share: float = 0.5,
) -> InstancePrecision:
    """Predicted-instance precision: the share of predictions that match a GT instance one-to-one.

    Same points as :func:`instance_segmentation_scores`. At each threshold the (GT, prediction) pairs are matched
    greedily by decreasing IoU, each GT instance and each prediction at most once, a pair only with IoU > threshold;
    so a fragment beside its object's own prediction is unmatched (above 0.5 a GT instance can overlap only one
    prediction that much anyway). A prediction with more than ``background_share`` of its evaluated points on GT
    background (id 0) predicts background, not an object, and is not scored (listed in ``background``); one that
    covers no evaluated point at all (a floater far from every labelled point) is scored, and unmatched.

    Args:
        pred_labels_at_gt: [M] predicted instance id at each GT point (-1 = noise).
        gt_instance: [M] GT instance id (0 background, < 0 ignored).
        predicted_ids: [K] every predicted instance id (those absent from the GT points too).
        iou_thresholds: the thresholds.
        background_share: above this share of background points a prediction is background.
    """
    pairs = _overlaps(pred_labels_at_gt, gt_instance)
    ids = np.unique(_np(predicted_ids, np.int64).reshape(-1))
    ids = ids[ids >= 0]
    missing = np.setdiff1d(pairs.pred_ids, ids)
    if missing.shape[0]:
        raise MetricsInputError(f"`predicted_ids` lacks the ids {missing[:5].tolist()} found at the GT points; pass "
                                f"every predicted instance id (e.g. unique(labels[labels >= 0])).")  # fmt: skip
    share = pairs.pred_background / np.maximum(pairs.pred_size, 1)
    background = pairs.pred_ids[share > background_share]
    scored = np.setdiff1d(ids, background)
    order = np.argsort(-pairs.iou, kind="stable")
    precision, unmatched = [], []
    for threshold in iou_thresholds:
        gt_taken, matched = set(), set()
        for e in order:
            if pairs.iou[e] <= threshold:
                break
            g, p = int(pairs.gt_index[e]), int(pairs.pred_ids[pairs.pred_index[e]])
            if g in gt_taken or p in matched or p not in scored:
                continue
            gt_taken.add(g)
            matched.add(p)
        precision.append(len(matched) / scored.shape[0] if scored.shape[0] else 1.0)
        unmatched.append(tuple(int(p) for p in scored if int(p) not in matched))
    return InstancePrecision(tuple(float(t) for t in iou_thresholds), tuple(precision), tuple(unmatched),
                             int(scored.shape[0]), tuple(int(p) for p in background))  # fmt: skip


class CountScores(NamedTuple):
    """Output of :func:`count_scores`: how many instances each category's query answers, against the truth."""

    categories: Tuple[str, ...]
    """The categories scored (those with a ground-truth count)."""
    predicted: Tuple[int, ...]
    """Instances the category's query selected."""
    ground_truth: Tuple[int, ...]
    """GT instances of the category."""
    error: Tuple[int, ...]
    """predicted - ground_truth (> 0: extra instances, e.g. fragments; < 0: merged or missed)."""
    right: float
    """Share of the categories whose count is right."""
    mean_abs_error: float
    """Mean |error|."""


def count_scores(predicted: Mapping[str, int], ground_truth: Mapping[str, int]) -> CountScores:
    """Per-category count error of the text queries: {category: selected instances} against {category: GT count}."""
    categories = tuple(c for c in ground_truth if c in predicted)
    if not categories:
        raise MetricsInputError("no category has both a query answer and a GT count; nothing to score.")
    pred = tuple(int(predicted[c]) for c in categories)
    gt = tuple(int(ground_truth[c]) for c in categories)
    error = tuple(p - g for p, g in zip(pred, gt))
    return CountScores(categories, pred, gt, error, float(np.mean([e == 0 for e in error])),
                       float(np.mean(np.abs(error))))  # fmt: skip


def count_table(scores: CountScores) -> Dict[str, Dict[str, int]]:
    """{category: {"predicted", "gt", "error"}} (what the evaluators write)."""
    return {c: {"predicted": p, "gt": g, "error": e}
            for c, p, g, e in zip(scores.categories, scores.predicted, scores.ground_truth, scores.error)}  # fmt: skip


def map_gt_points_to_gaussians(
    gt_points: ArrayLike, gaussian_means: ArrayLike, max_distance: Optional[float] = None, num_jobs: int = 2
) -> np.ndarray:
    """Nearest Gaussian of every GT point (GT → Gaussians direction, KD-tree over the Gaussian means).

    Args:
        gt_points: [M, 3] GT vertices, in the Gaussians' coordinate frame.
        gaussian_means: [N, 3].
        max_distance: GT points with no Gaussian this close get -1 (they then count as unpredicted), or None.
        num_jobs: query threads.

    Returns:
        [M] int64 Gaussian index, -1 where none within max_distance.
    """
    from ilov3splat_ns.clustering.two_stage import nearest_neighbors

    points = _np(gt_points, np.float64)
    means = _np(gaussian_means, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or means.ndim != 2 or means.shape[1] != 3 or means.shape[0] == 0:
        raise MetricsInputError(
            f"`gt_points` must be [M, 3] and `gaussian_means` [N ≥ 1, 3], got {points.shape} and {means.shape}."
        )
    return nearest_neighbors(points, means, max_distance, num_jobs)[0]


def labels_at_points(labels: ArrayLike, gaussian_indices: ArrayLike) -> np.ndarray:
    """[M] the Gaussian labels [N] gathered at ``gaussian_indices`` [M] (-1 where the index is -1)."""
    lab = _np(labels, np.int64).reshape(-1)
    idx = _np(gaussian_indices, np.int64).reshape(-1)
    out = np.full(idx.shape, -1, np.int64)
    found = idx >= 0
    out[found] = lab[idx[found]]
    return out


# ----------------------------------------------------------------------------------------------------------------
# 2D selection (LERF-OVS)


def mask_iou(pred: ArrayLike, gt: ArrayLike) -> float:
    """IoU of two bool [H, W] masks (1.0 when both are empty)."""
    p = _np(pred).astype(bool)
    g = _np(gt).astype(bool)
    if p.shape != g.shape or p.ndim != 2:
        raise MetricsInputError(
            f"masks must both be [H, W] of the same size, got {p.shape} and {g.shape}; render the "
            f"selection at the label image's resolution."
        )
    union = int(np.logical_or(p, g).sum())
    if union == 0:
        return 1.0
    return int(np.logical_and(p, g).sum()) / union


class SelectionScores(NamedTuple):
    """mIoU and mAcc over (frame, category) pairs."""

    miou: float
    """Mean IoU over the pairs."""
    macc: float
    """Fraction of pairs with IoU > the threshold."""
    count: int
    """Number of pairs."""


def selection_scores(ious: Union[Sequence[float], np.ndarray], iou_threshold: float = 0.25) -> SelectionScores:
    """mIoU and mAcc@0.25 of one scene from its per-(frame, category) IoUs (OpenGaussian's LERF-OVS protocol)."""
    values = np.asarray(ious, dtype=np.float64).reshape(-1)
    if values.shape[0] == 0:
        raise MetricsInputError("no IoUs to score; the scene has no annotated (frame, category) pair.")
    return SelectionScores(float(values.mean()), float((values > iou_threshold).mean()), int(values.shape[0]))


def format_score(value: float, decimals: int = 3) -> str:
    """A score in [0, 1] as text with `decimals` decimals, or more where fewer would round it to 0 or 1 (0.9998
    reads "0.9998", not "1.000"); at most 6."""
    value = float(value)
    while decimals < 6 and 0.0 < value < 1.0 and round(value, decimals) in (0.0, 1.0):
        decimals += 1
    return f"{value:.{decimals}f}"
