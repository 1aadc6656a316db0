"""Semantic losses of Ilov3Splat (docs/method.md §3-5) and the schedule that switches them on.

All losses are pure functions of per-pixel tensors. ``P`` is the number of pixels the caller kept (a whole view
flattened, or a random subsample of it); every function works the same on either.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from ilov3splat_ns.errors import Ilov3SplatError, InternalError


class LossInputError(InternalError):
    """A semantic loss received tensors of the wrong shape or dtype."""


class SemanticScheduleError(Ilov3SplatError):
    """A semantic start step or ramp that the run's flags set and that cannot work."""


def _check_pixels(name: str, tensor: Tensor, num_pixels: int, ndim: int) -> None:
    if tensor.ndim != ndim or tensor.shape[0] != num_pixels:
        expected = "[P]" if ndim == 1 else "[P, D]"
        raise LossInputError(
            f"`{name}` must have shape {expected} with P={num_pixels}, "
            f"got {tuple(tensor.shape)}; flatten the image to pixels first."
        )


def _check_valid(valid: Tensor, num_pixels: int) -> None:
    _check_pixels("valid", valid, num_pixels, ndim=1)
    if valid.dtype != torch.bool:
        raise LossInputError(f"`valid` must be a bool mask, got {valid.dtype}; pass e.g. `ids >= 0`.")


def _check_pred_target(pred: Tensor, target: Tensor, shape_label: str) -> None:
    """``pred`` is [P, D] and ``target`` has its shape (``shape_label`` names the shape in the message)."""
    if pred.ndim != 2:
        raise LossInputError(f"`pred` must be {shape_label}, got {tuple(pred.shape)}.")
    if target.shape != pred.shape:
        raise LossInputError(f"`target` shape {tuple(target.shape)} != `pred` shape {tuple(pred.shape)}.")


def _zero_like_graph(tensor: Tensor) -> Tensor:
    """A 0-d zero that is still attached to ``tensor``'s graph, so ``backward()`` works on an empty batch."""
    return tensor.sum() * 0.0


def language_huber_loss(pred: Tensor, target: Tensor, valid: Tensor, delta: float = 1.25) -> Tensor:
    """Huber loss between the decoded language map and the hybrid CLIP target (docs/method.md §3).

    Huber per channel with threshold ``delta`` (0.5 x² below, delta·(|x| − delta/2) above), summed over the
    channels, averaged over the valid pixels. Authors' settings: delta = 1.25, channel sum; the loss weight
    (authors 0.1, paper 0.5) is applied by the caller.

    Args:
        pred: [P, D] decoded CLIP embeddings.
        target: [P, D] CLIP targets.
        valid: [P] bool, True where the pixel has a target.
        delta: Huber threshold.

    Returns:
        0-d tensor; zero (still differentiable w.r.t. ``pred``) when no pixel is valid.
    """
    _check_pred_target(pred, target, "[P, D]")
    _check_valid(valid, pred.shape[0])
    if delta <= 0:
        raise LossInputError(f"Huber `delta` must be > 0, got {delta}.")
    # A weighted mean instead of indexing by `valid`, whose size the host would wait for (a GPU sync). Invalid
    # pixels are compared with themselves (loss and gradient 0), so NaN/inf targets there cannot leak in.
    target = torch.where(valid[:, None], target.to(pred.dtype), pred.detach())
    per_pixel = F.huber_loss(pred, target, reduction="none", delta=delta).sum(dim=-1)  # [P]
    weight = valid.to(pred.dtype)
    return (per_pixel * weight).sum() / weight.sum().clamp_min(1.0)


class InstanceLossTerms(NamedTuple):
    """Terms of the instance contrastive loss; all 0-d tensors."""

    total: Tensor
    """positive + neg_weight · negative."""
    positive: Tensor
    """L_pos: pull of each pixel towards its mask's prototype."""
    negative: Tensor
    """L_neg: hinge pushing prototypes of different masks at least sqrt(gamma) apart (unweighted)."""


def instance_contrastive_loss(
    instance_features: Tensor,
    mask_ids: Tensor,
    gamma: float = 1.0,
    neg_weight: float = 0.1,
    reduction: Literal["paper", "mean"] = "paper",
    num_masks: Optional[int] = None,
) -> InstanceLossTerms:
    """Prototype contrastive loss on the rendered instance map (docs/method.md §4).

    For every mask k present among the given pixels, the prototype r_k is the mean of the rendered features over
    the mask's pixels (differentiable, from the same map). Then

        L_pos = Σ_k (1/|M_k|) Σ_{p∈M_k} ‖F(p) − r_k‖²
        L_neg = Σ_{k≠k'} ReLU(γ − ‖r_k − r_k'‖²)      (ordered pairs, as written, so each pair counts twice)
        total = L_pos + neg_weight · L_neg

    ``reduction="paper"`` keeps the sums as written (paper: γ = 1, neg_weight = 0.1). ``reduction="mean"``
    divides L_pos by the number of masks and L_neg by the number of ordered pairs K(K−1) (authors' settings,
    which use neg_weight = 1). Masks are those with at least one pixel among the P given: a mask of the view that
    a pixel subsample missed is simply absent, so the loss is an estimate over the kept pixels. With fewer than
    two masks L_neg is zero.

    Args:
        instance_features: [P, Di] rendered instance features.
        mask_ids: [P] int64 SAM mask id per pixel, −1 for no mask. Ids need not be contiguous (each id is a slot).
        gamma: hinge margin on the squared prototype distance.
        neg_weight: weight of L_neg in ``total``.
        reduction: "paper" (sums) or "mean" (means over masks / pairs).
        num_masks: K, an upper bound on the ids (the view's mask count); None: max(mask_ids) + 1, which makes
            the host wait for the GPU once.

    Returns:
        InstanceLossTerms(total, positive, negative), each 0-d; zeros (still on the graph) if no pixel has a mask.
    """
    if instance_features.ndim != 2:
        raise LossInputError(f"`instance_features` must be [P, Di], got {tuple(instance_features.shape)}.")
    _check_pixels("mask_ids", mask_ids, instance_features.shape[0], ndim=1)
    if mask_ids.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
        raise LossInputError(f"`mask_ids` must be an integer tensor (−1 = no mask), got {mask_ids.dtype}.")
    if reduction not in ("paper", "mean"):
        raise LossInputError(f"`reduction` must be 'paper' or 'mean', got {reduction!r}.")

    # Masks sit in fixed slots 0..K-1 (their ids) plus a slot K for no-mask pixels, so no step needs the number of
    # masks present (torch.unique, boolean indexing) and the host never waits for the GPU; absent masks weigh 0.
    if num_masks is None:
        num_masks = int(mask_ids.max()) + 1 if mask_ids.numel() else 0  # one sync; callers that know K pass it
    features = instance_features
    in_mask = mask_ids >= 0
    slot = torch.where(in_mask, mask_ids.long(), num_masks)  # [P]
    counts = torch.zeros(num_masks + 1, dtype=features.dtype, device=features.device)
    counts = counts.index_add(0, slot, torch.ones_like(slot, dtype=features.dtype))[:num_masks]  # [K]
    present = counts > 0
    safe_counts = counts.clamp_min(1.0)
    sums = torch.zeros(num_masks + 1, features.shape[1], dtype=features.dtype, device=features.device)
    prototypes = sums.index_add(0, slot, features)[:num_masks] / safe_counts[:, None]  # [K, Di]

    padded = torch.cat([prototypes, prototypes.new_zeros(1, prototypes.shape[1])])  # slot K: no-mask pixels
    sq_to_prototype = (features - padded[slot]).pow(2).sum(dim=-1) * in_mask  # [P]
    spread = torch.zeros(num_masks + 1, dtype=features.dtype, device=features.device)
    per_mask_spread = spread.index_add(0, slot, sq_to_prototype)[:num_masks] / safe_counts  # [K], 0 where absent

    # Squared distances by explicit differences: exact zeros on the diagonal and a finite gradient everywhere
    # (cdist's sqrt has none at 0).
    sq_between = (prototypes[:, None, :] - prototypes[None, :, :]).pow(2).sum(dim=-1)  # [K, K]
    eye = torch.eye(num_masks, dtype=torch.bool, device=features.device)
    pairs = present[:, None] & present[None, :] & ~eye  # ordered pairs of distinct present masks
    hinge = F.relu(gamma - sq_between) * pairs

    if reduction == "paper":
        positive = per_mask_spread.sum()
        negative = hinge.sum()
    else:
        num_present = present.sum().to(features.dtype)
        positive = per_mask_spread.sum() / num_present.clamp_min(1.0)
        negative = hinge.sum() / (num_present * (num_present - 1)).clamp_min(1.0)
    return InstanceLossTerms(total=positive + neg_weight * negative, positive=positive, negative=negative)


def dino_loss(pred: Tensor, target: Tensor, valid: Optional[Tensor] = None) -> Tensor:
    """MSE between decoded and cached DINO features (docs/method.md §5), mean over valid pixels and channels.

    Args:
        pred: [P, Dd] decoded DINO features.
        target: [P, Dd] cached DINO features (already PCA-reduced to Dd).
        valid: [P] bool or None (all pixels valid).

    Returns:
        0-d tensor; zero (still differentiable w.r.t. ``pred``) when no pixel is valid.
    """
    _check_pred_target(pred, target, "[P, Dd]")
    if valid is not None:
        _check_valid(valid, pred.shape[0])
        pred, target = pred[valid], target[valid]
    if pred.numel() == 0:
        return _zero_like_graph(pred)
    return F.mse_loss(pred, target.to(pred.dtype))


def check_semantic_schedule(
    max_num_iterations: int,
    semantic_start_step: int,
    iterations_flag: str = "--max-num-iterations",
    start_flag: str = "--pipeline.model.semantic-start-step",
) -> None:
    """A training run of `max_num_iterations` steps must reach the semantic losses' start step: otherwise the heads
    are never trained and every selection scores an mIoU of 0. Raises SemanticScheduleError naming both flags."""
    if max_num_iterations < 1 or not 0 <= semantic_start_step < max_num_iterations:
        raise SemanticScheduleError(f"{start_flag} {semantic_start_step} / {iterations_flag} {max_num_iterations}: need 0 <= "
                             f"start < iterations (semantic training starts at the start step; a run that ends "
                             f"before it has untrained semantic heads)")  # fmt: skip


@dataclass
class SemanticLossSchedule:
    """When a semantic loss is on, and how strongly (multiplies the loss weight).

    factor(step) = 0 for step < start_step, then (step − start_step + 1) / ramp_steps until it reaches 1, so the
    loss is active (factor > 0) exactly from ``start_step`` and at full weight from start_step + ramp_steps − 1.
    Authors' settings: all semantic losses start at 10k; the instance loss ramps over 2k steps.
    """

    start_step: int = 0
    """First training step at which the loss is applied."""
    ramp_steps: int = 0
    """Steps of linear ramp-in from start_step; 0 = full weight at once."""

    def __post_init__(self) -> None:
        if self.start_step < 0 or self.ramp_steps < 0:  # both come from flags (--pipeline.model.*)
            raise SemanticScheduleError(
                f"semantic loss schedule: start step {self.start_step} and ramp {self.ramp_steps} must be >= 0 "
                f"(--pipeline.model.semantic-start-step, --pipeline.model.instance-ramp-steps)"
            )

    def active(self, step: int) -> bool:
        """Whether the loss contributes at ``step`` (lets the caller skip computing it)."""
        return step >= self.start_step

    def factor(self, step: int) -> float:
        """Weight multiplier in [0, 1] at ``step``."""
        if step < self.start_step:
            return 0.0
        if self.ramp_steps == 0:
            return 1.0
        return min(1.0, (step - self.start_step + 1) / self.ramp_steps)
