"""SAM "whole" masks of a view, painted into an id map (docs/method.md §1, LangSplat's `l` level).

SAM answers each point prompt of a dense grid with three masks (multimask output); LangSplat's modified
generator files output k of every prompt under level k (0 = s, 1 = m, 2 = l) and keeps level `l` as the
object-level ("whole") masks. The stock `SamAutomaticMaskGenerator` does not expose the level, so
`WholeLevelPredictor` keeps only output index 2 of every prompt; everything after it is SAM's own pipeline
(predicted-IoU and stability filters, box NMS within and across crops, small-region cleanup), followed by
LangSplat's mask NMS (`mask_nms`: IoU, score and containment). `paint_masks` then draws the survivors into one id
map, larger masks first so smaller ones stay visible on top of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np
import torch
from torch import Tensor, nn

CONTAINED_FRACTION = 0.85
"""A mask with at least this fraction of its area inside another ... (LangSplat's mask_nms)"""
CONTAINER_FRACTION = 0.5
"""... that it covers less than this fraction of, is a part of that larger mask (LangSplat's mask_nms)."""
WHOLE_LEVEL_INDEX = 2
"""Index of SAM's multimask output kept as the "whole" mask (LangSplat: 0 = s, 1 = m, 2 = l)."""


@dataclass(frozen=True)
class MaskGeneratorSettings:
    """SAM automatic mask generation and post-processing (defaults: LangSplat's preprocess.py)."""

    points_per_side: int = 32
    """Prompts per image side of the dense point grid (points_per_side² prompts per crop)."""
    points_per_batch: int = 64
    """Prompts decoded at once (GPU batch)."""
    pred_iou_thresh: float = 0.7
    """Drop masks whose predicted IoU is at most this (0 disables)."""
    stability_score_thresh: float = 0.85
    """Drop masks whose stability score is below this (0 disables)."""
    box_nms_thresh: float = 0.7
    """Box IoU above which SAM's NMS drops the lower-IoU duplicate within a crop."""
    crop_n_layers: int = 1
    """Extra layers of image crops SAM reruns on (0: the full image only)."""
    crop_nms_thresh: float = 0.7
    """Box IoU of SAM's NMS across crops."""
    crop_n_points_downscale_factor: int = 1
    """Prompts per side shrink by this factor per crop layer."""
    min_mask_region_area: int = 100
    """Fill holes and remove islands smaller than this many pixels (0 disables; needs OpenCV)."""
    nms_iou_thresh: float = 0.8
    """Mask NMS: drop a mask whose IoU with a higher-scored one exceeds this."""
    nms_score_thresh: float = 0.7
    """Mask NMS: drop masks whose score (stability × predicted IoU) is at most this."""
    nms_inner_thresh: float = 0.5
    """Mask NMS: drop a mask lying inside a much larger one when 1 − (overlap fractions' product) exceeds this."""
    nms_min_keep: int = 3
    """Mask NMS: when no mask passes the score threshold, keep this many best-scored ones (LangSplat)."""
    min_visible_pixels: int = 1
    """After painting, masks with fewer visible pixels are dropped (their pixels become −1)."""


def _whole_level_predictor_class():
    from segment_anything import SamPredictor

    class WholeLevelPredictor(SamPredictor):
        """SamPredictor whose multimask output is reduced to output index 2 ("whole"), [B, 1, H, W]."""

        def predict_torch(self, *args, **kwargs):
            masks, iou_preds, low_res = super().predict_torch(*args, **kwargs)
            if masks.shape[1] == 3:
                keep = slice(WHOLE_LEVEL_INDEX, WHOLE_LEVEL_INDEX + 1)
                return masks[:, keep], iou_preds[:, keep], low_res[:, keep]
            return masks, iou_preds, low_res

    return WholeLevelPredictor


def make_mask_generator(sam: nn.Module, settings: MaskGeneratorSettings):
    """SamAutomaticMaskGenerator over `sam` that proposes one "whole" mask per prompt."""
    from segment_anything import SamAutomaticMaskGenerator

    generator = SamAutomaticMaskGenerator(
        model=sam,
        points_per_side=settings.points_per_side,
        points_per_batch=settings.points_per_batch,
        pred_iou_thresh=settings.pred_iou_thresh,
        stability_score_thresh=settings.stability_score_thresh,
        box_nms_thresh=settings.box_nms_thresh,
        crop_n_layers=settings.crop_n_layers,
        crop_nms_thresh=settings.crop_nms_thresh,
        crop_n_points_downscale_factor=settings.crop_n_points_downscale_factor,
        min_mask_region_area=settings.min_mask_region_area,
        output_mode="binary_mask",
    )
    # The base class builds a plain SamPredictor; its _process_batch flattens whatever number of outputs per
    # prompt the predictor returns, so swapping the predictor is the whole change.
    generator.predictor = _whole_level_predictor_class()(sam)
    return generator


def mask_nms(
    masks: Tensor,
    scores: Tensor,
    iou_thresh: float = 0.8,
    score_thresh: float = 0.7,
    inner_thresh: float = 0.5,
    min_keep: int = 3,
    pixel_chunk: int = 1 << 18,
) -> Tensor:
    """LangSplat's mask non-maximum suppression, vectorised.

    A mask is kept when (1) no higher-scored mask has IoU > iou_thresh with it, (2) its score exceeds
    score_thresh (if none does, the `min_keep` best are eligible), and (3) it is not a part of a larger mask:
    ≥ 85 % of it inside a mask of which it covers < 50 %, with 1 − (product of the two fractions) > inner_thresh.

    Args:
        masks: [N, H, W] bool.
        scores: [N] float (stability score × predicted IoU).
        pixel_chunk: pixels per step of the pairwise intersection count (bounds memory to N × pixel_chunk floats).

    Returns:
        [M] int64 indices into masks of the kept masks, by decreasing score.
    """
    num = masks.shape[0]
    if num == 0:
        return torch.zeros(0, dtype=torch.int64)
    order = torch.argsort(scores.float().cpu(), descending=True, stable=True)
    flat = masks.reshape(num, -1)
    device = flat.device
    order_dev = order.to(device)
    inter = torch.zeros(num, num, dtype=torch.float64, device=device)
    for start in range(0, flat.shape[1], pixel_chunk):
        chunk = flat[order_dev, start : start + pixel_chunk].float()
        inter += (chunk @ chunk.T).double()  # float32 counts are exact below 2^24 pixels per chunk
    inter = inter.cpu()
    area = inter.diagonal().clone()
    union = area[:, None] + area[None, :] - inter
    iou = inter / union.clamp_min(1.0)
    keep_iou = torch.triu(iou, diagonal=1).amax(dim=0) <= iou_thresh
    inside = inter / area[:, None].clamp_min(1.0)  # inside[a, b]: fraction of mask a covered by mask b
    part = (inside >= CONTAINED_FRACTION) & (inside.T < CONTAINER_FRACTION) & (1.0 - inside * inside.T > inner_thresh)
    part.fill_diagonal_(False)
    keep_part = ~part.any(dim=1)
    sorted_scores = scores.float().cpu()[order]
    keep_score = sorted_scores > score_thresh
    if not bool(keep_score.any()):
        keep_score[: max(0, min_keep)] = True
    keep = keep_iou & keep_part & keep_score
    return order[keep]


def paint_masks(masks: np.ndarray, scores: np.ndarray, min_visible_pixels: int = 1) -> np.ndarray:
    """Paint binary masks into one id map: larger masks first, so a smaller mask stays visible on top.

    Rule: masks are sorted by decreasing area (ties: decreasing score, then input order) and painted in that
    order, each overwriting the pixels it covers; a pixel thus gets the smallest mask covering it. Masks left
    with fewer than `min_visible_pixels` visible pixels are dropped and the rest repainted (their pixels go to
    the mask underneath, or −1), until every mask left passes; they are numbered 0..K−1 in painting order
    (id 0 = the largest). Pixels no mask covers are −1.

    Args:
        masks: [N, H, W] bool.
        scores: [N] float, tie-break between masks of equal area.

    Returns:
        [H, W] int32 id map.
    """
    num = masks.shape[0]
    height, width = masks.shape[1:] if masks.ndim == 3 else (0, 0)
    if num == 0:
        return np.full((height, width), -1, dtype=np.int32)
    areas = masks.reshape(num, -1).sum(axis=1)
    order = list(np.lexsort((np.arange(num), -np.asarray(scores, dtype=np.float64), -areas)))
    while True:
        painted = np.full((height, width), -1, dtype=np.int32)
        for rank, index in enumerate(order):
            painted[masks[index]] = rank
        counts = np.bincount(painted[painted >= 0], minlength=len(order))
        passing = counts >= max(1, min_visible_pixels)
        if passing.all():
            return painted
        # Removing a mask only uncovers pixels of the others, so their counts never drop: this terminates.
        order = [index for index, ok in zip(order, passing) if ok]


def generate_id_map(generator, image: np.ndarray, settings: MaskGeneratorSettings) -> Tuple[np.ndarray, Dict[str, int]]:
    """Whole-mask id map of one image.

    Args:
        generator: from make_mask_generator.
        image: [H, W, 3] uint8 RGB.
        settings: the NMS and painting settings.

    Returns:
        ([H, W] int32 id map, −1 = no mask; counts {"proposals", "after_nms", "painted"}).
    """
    records = generator.generate(image)
    height, width = image.shape[:2]
    if not records:
        return np.full((height, width), -1, dtype=np.int32), {"proposals": 0, "after_nms": 0, "painted": 0}
    masks = np.stack([np.asarray(r["segmentation"], dtype=bool) for r in records])
    scores = np.asarray([r["stability_score"] * r["predicted_iou"] for r in records], dtype=np.float64)
    device = generator.predictor.device
    keep = mask_nms(
        torch.from_numpy(masks).to(device),
        torch.from_numpy(scores),
        settings.nms_iou_thresh,
        settings.nms_score_thresh,
        settings.nms_inner_thresh,
        settings.nms_min_keep,
    ).numpy()
    id_map = paint_masks(masks[keep], scores[keep], settings.min_visible_pixels)
    return id_map, {"proposals": len(records), "after_nms": int(keep.size), "painted": int(id_map.max()) + 1}
