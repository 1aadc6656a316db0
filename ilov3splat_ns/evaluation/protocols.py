"""The two semantic protocols of docs/method.md §7 on a trained run, shared by `ns-eval` (the Ilov3Splat pipeline), the
standalone evaluators (`ilov3splat-eval-selection`, `ilov3splat-eval-instances`) and `ilov3splat-benchmark`.

3D object selection: one text query per category; the selected Gaussians' rendered silhouette (selected share of
the accumulated opacity >= 0.5) in each labelled view, rendered at the label's resolution, against the category's
mask; IoU per (frame, category) pair of the categories the frame shows; mIoU = mean over the pairs, mAcc@0.25 =
fraction of pairs with IoU > 0.25 (OpenGaussian's LERF-OVS protocol).

Where the labels know how many instances each category has (instance maps), the count of instances each query
selected is scored against it (`evaluation.metrics.count_scores`).

Class-agnostic instance segmentation: every labelled point takes the instance of its nearest Gaussian (GT ->
Gaussians, in the scene's frame); each GT instance is matched to the prediction of best IoU; mIoU and mAcc@0.25
over GT instances (`evaluation.metrics.instance_segmentation_scores`; background evaluated, not scored), the worst
GT instance, and the predicted-instance precision at IoU 0.25 / 0.5 (`evaluation.metrics.instance_precision`:
fragments and floaters are predictions that match no GT instance).

Both read the model only through `TrainedRun`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Dict, List, Optional, Tuple

import numpy as np
import torch
import tyro

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.encoders.base import TextEncoder
from ilov3splat_ns.evaluation.labels import LabelsError, PointLabels, SelectionLabels
from ilov3splat_ns.evaluation.metrics import (
    count_scores,
    count_table,
    instance_precision,
    instance_segmentation_scores,
    labels_at_points,
    map_gt_points_to_gaussians,
    mask_iou,
    selection_scores,
)
from ilov3splat_ns.formats.scannet import SCANNET_EXCLUDED_CLASSES
from ilov3splat_ns.query.scene_query import answer_queries
from ilov3splat_ns.query.selection import SelectionConfig
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.io import atomic_open, file_slug

_LEGACY = "--pipeline.semantic-eval."  # ns-train's flags from before the selection settings were nested


@dataclass
class EvaluationSelection(SelectionConfig):
    """`SelectionConfig` with the evaluation's floor; ns-train's older flat flags still set it."""

    threshold: Annotated[float, tyro.conf.arg(aliases=(_LEGACY + "selection-threshold",))] = SelectionConfig.threshold
    """Keep clusters with mean relevancy >= threshold (absolute) or >= threshold x the best (relative)."""
    min_score: Annotated[float, tyro.conf.arg(aliases=(_LEGACY + "selection-min-score",))] = 0.0
    """Mean relevancy a cluster needs to be selected at all. 0 = the authors' protocol: each category the labels name
    for a view is answered by its best cluster (and those within the threshold of it); ilov3splat-query's floor is
    for open queries, where "nothing matches" is a valid answer."""


@dataclass
class SemanticEvalConfig:
    """Settings of the semantic metrics (`ns-eval` reads them from the run's pipeline config)."""

    labels: Optional[Path] = None
    """LERF-OVS label folder (label/<scene>/); default: SCENE/label/ or SCENE/../label/<scene>/ when present."""
    gt_points: Optional[Path] = None
    """A gt_points.npz for the instance protocol; default: ScanNet's annotation files, else SCENE/gt_points.npz."""
    exclude_classes: Tuple[str, ...] = SCANNET_EXCLUDED_CLASSES
    """ScanNet classes that count as background (not GT instances) in the class-agnostic protocol."""
    selection: EvaluationSelection = field(default_factory=EvaluationSelection)
    """How the text queries select (see ilov3splat-query)."""
    iou_threshold: float = 0.25
    """mAcc counts pairs / GT instances with IoU above this."""
    precision_thresholds: Tuple[float, ...] = (0.25, 0.5)
    """Predicted-instance precision: a prediction matches a GT instance one-to-one with IoU above each of these."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings (per-scene min cluster size: configs/)."""

    def __setstate__(self, state: Dict) -> None:
        # A run's config.yml written before the selection settings were one `selection` keeps the flat fields.
        state = dict(state)
        legacy = {
            key: state.pop(f"selection_{key}") for key in ("threshold", "min_score") if f"selection_{key}" in state
        }
        state.setdefault("selection", EvaluationSelection(**legacy))
        self.__dict__.update(state)


def _camera_at(camera, height: int, width: int):
    """The camera with its intrinsics scaled to render at width x height (the label's resolution)."""
    from nerfstudio.cameras.cameras import Cameras

    h, w = int(camera.height.item()), int(camera.width.item())
    if (h, w) == (height, width):
        return camera
    sx, sy = width / w, height / h
    if abs(sx - sy) > 0.02 * max(sx, sy):
        raise LabelsError(f"labels are {width}x{height} but the frame is {w}x{h} (another aspect ratio); label the "
                          f"images the run was trained on")  # fmt: skip
    return Cameras(camera_to_worlds=camera.camera_to_worlds, fx=camera.fx * sx, fy=camera.fy * sy,
                   cx=camera.cx * sx, cy=camera.cy * sy, width=width, height=height,
                   camera_type=camera.camera_type)  # fmt: skip


def _write_comparison(path: Path, gt: np.ndarray, pred: np.ndarray) -> None:
    """PNG of the GT mask | the selection mask | overlap (green both, red GT only, blue selection only)."""
    from PIL import Image

    white = np.stack([gt, gt, gt], -1).astype(np.uint8) * 255
    selected = np.stack([pred, pred, pred], -1).astype(np.uint8) * 255
    overlap = np.zeros(gt.shape + (3,), np.uint8)
    overlap[gt & pred] = (0, 200, 0)
    overlap[gt & ~pred] = (220, 0, 0)
    overlap[~gt & pred] = (0, 80, 255)
    gap = np.full((gt.shape[0], 4, 3), 128, np.uint8)
    with atomic_open(path) as f:
        Image.fromarray(np.concatenate([white, gap, selected, gap, overlap], axis=1)).save(f, format="PNG")


@torch.no_grad()
def evaluate_selection(
    run: TrainedRun,
    labels: SelectionLabels,
    config: SemanticEvalConfig,
    text_encoder: Optional[TextEncoder] = None,
    mask_dir: Optional[Path] = None,
) -> Dict:
    """The 3D object selection protocol; returns {"miou", "macc", "count", "pairs", "per_category", "per_view",
    "worst_view", "worst_pair", "counts", "count_right", ...} (`per_view_selection`; the counts, {category:
    {"predicted", "gt", "error"}} and the share of categories counted right, where the labels know the GT counts,
    else None).

    Args:
        mask_dir: when given, one PNG per (frame, category) pair, `<frame>/<category>.png`: GT | selection | overlap.
    """
    categories = labels.categories
    results = answer_queries(run, categories, text_encoder, selection=config.selection,
                             clustering=config.clustering)  # fmt: skip
    selections = torch.stack([result.selection.mask for result in results], dim=-1).to(run.device).float()
    cameras = dict(run.views(labels.split))
    index = {category: q for q, category in enumerate(categories)}
    pairs: List[Dict] = []
    for frame in labels.frames:
        if frame.stem not in cameras:
            raise LabelsError(f"{labels.location}: frame '{frame.stem}' is not a {labels.split} view of the run")
        camera = _camera_at(cameras[frame.stem], frame.height, frame.width)
        rendered = (run.render(camera, selections)[0] >= 0.5).cpu().numpy()  # [H, W, Q] silhouettes
        for category, target in frame.masks().items():
            predicted = rendered[..., index[category]]
            pairs.append({"view": frame.stem, "category": category, "iou": mask_iou(predicted, target)})
            if mask_dir is not None:
                _write_comparison(
                    Path(mask_dir) / frame.stem / f"{file_slug(category, 'category')}.png", target, predicted
                )
    scores = selection_scores([p["iou"] for p in pairs], config.iou_threshold)
    per_category = {c: float(np.mean([p["iou"] for p in pairs if p["category"] == c] or [0.0])) for c in categories}
    counts = None
    if labels.instance_counts:
        counts = count_scores({r.text: len(r.selection.instances) for r in results}, labels.instance_counts)
    return {"source": labels.source, "labels": str(labels.location), "miou": scores.miou, "macc": scores.macc,
            "count": scores.count, "iou_threshold": config.iou_threshold, "pairs": pairs,
            "per_category": per_category, **per_view_selection(pairs),
            "counts": None if counts is None else count_table(counts),
            "count_right": None if counts is None else counts.right,
            "queries": {r.text: {"scale": round(r.scale, 4), "instances": len(r.selection.instances)}
                        for r in results}}  # fmt: skip


def per_view_selection(pairs: List[Dict]) -> Dict:
    """The per-view side of the selection pairs: {"per_view": {view: mIoU over its categories}, "worst_view":
    {"view", "miou"}, "worst_pair": {"view", "category", "iou"}} (None for both worst entries without pairs)."""
    views: Dict[str, List[float]] = {}
    for pair in pairs:
        views.setdefault(pair["view"], []).append(pair["iou"])
    per_view = {view: float(np.mean(ious)) for view, ious in views.items()}
    worst_view = min(per_view, key=per_view.get) if per_view else None
    worst_pair = min(pairs, key=lambda p: p["iou"]) if pairs else None
    return {"per_view": per_view,
            "worst_view": {"view": worst_view, "miou": per_view[worst_view]} if worst_view is not None else None,
            "worst_pair": dict(worst_pair) if worst_pair is not None else None}  # fmt: skip


def evaluate_instances(run: TrainedRun, points: PointLabels, config: SemanticEvalConfig) -> Dict:
    """The class-agnostic instance protocol; returns {"miou", "macc", "count", "per_instance", "worst_instance",
    "precision", "unmatched", "background_predicted", ...} (precision and unmatched ids keyed by threshold)."""
    labels = run.clustering(config.clustering).labels.numpy()
    nearest = map_gt_points_to_gaussians(points.points, run.gaussians_in_scene_frame())
    at_points = labels_at_points(labels, nearest)
    scores = instance_segmentation_scores(at_points, points.instance, config.iou_threshold)
    precision = instance_precision(at_points, points.instance, np.unique(labels[labels >= 0]),
                                   config.precision_thresholds)  # fmt: skip
    worst = int(np.argmin(scores.best_iou)) if len(scores.gt_ids) else None
    return {"source": points.source, "gt": str(points.location), "miou": scores.miou, "macc": scores.macc,
            "worst_instance": None if worst is None else {"instance": int(scores.gt_ids[worst]),
                                                          "iou": float(scores.best_iou[worst])},
            "count": int(len(scores.gt_ids)), "iou_threshold": config.iou_threshold,
            "precision": {f"{t:g}": v for t, v in zip(precision.iou_thresholds, precision.precision)},
            "unmatched": {f"{t:g}": list(u) for t, u in zip(precision.iou_thresholds, precision.unmatched)},
            "background_predicted": list(precision.background),
            "num_gt": int(len(scores.gt_ids)), "num_predicted": int(labels.max() + 1), "excluded_classes": list(points.excluded_classes),
            "per_instance": {int(g): {"iou": float(i), "matched": int(m)}
                             for g, i, m in zip(scores.gt_ids, scores.best_iou, scores.matched_pred)}}  # fmt: skip
