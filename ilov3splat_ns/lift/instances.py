"""Instance identity of lifted Gaussians: masks of different views associated through the Gaussians they share, then
per-Gaussian instance features that the project's two-stage clustering decodes (docs/lifting.md).

Association (a graph merge): mask a of view u and mask b of view v are linked when the Gaussians whose majority mask
they are overlap: IoU = |G_a ∩ G_b| / (|G_a ∩ seen(v)| + |G_b ∩ seen(u)| - |G_a ∩ G_b|) >= `min_iou`, each set
restricted to the Gaussians both views see (an object half hidden in one view is not penalised for it). The
connected components of the links are the scene's instances.

Features: instance g gets a random unit code c_g in R^d (seeded); Gaussian i the code of the instance with the most
of its blending weight inside that instance's masks (summed over views), or 0 when no mask of any view holds most of
its weight in that view. HDBSCAN (stage 1) finds the codes and the spatial split (stage 2) separates apart
instances, as for trained features. A vote-weighted mix of the codes instead (boundary Gaussians between their
instances) made HDBSCAN find the mixtures as clusters of their own: demo scene 3D instance mIoU 0.713 against 0.976
(docs/lifting.md).
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np
import torch
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from torch import Tensor


def associate_masks(
    assignments: Sequence[np.ndarray], visible: Sequence[np.ndarray], mask_view: Sequence[int], num_gaussians: int,
    min_iou: float = 0.5,
) -> Tuple[np.ndarray, int]:  # fmt: skip
    """Instance id [M] of every mask (of all views) and the instance count.

    Args:
        assignments: per view [a, 3] (gaussian, global mask id, weight) of each Gaussian's majority mask.
        visible: per view the ids of the Gaussians it sees.
        mask_view: [M] the view of each global mask id.
        num_gaussians: N.
        min_iou: masks of two views whose Gaussians overlap at least this much are the same instance.
    """
    num_masks, num_views = len(mask_view), len(visible)
    if num_masks == 0:
        return np.zeros(0, np.int64), 0
    pairs = np.concatenate(assignments) if assignments else np.zeros((0, 3))
    gaussians, masks = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    membership = sparse.csr_matrix((np.ones(len(pairs)), (gaussians, masks)), shape=(num_gaussians, num_masks))
    seen_rows = np.concatenate(visible) if visible else np.zeros(0, np.int64)
    seen_cols = np.repeat(np.arange(num_views), [len(v) for v in visible])
    seen = sparse.csr_matrix((np.ones(len(seen_rows)), (seen_rows, seen_cols)), shape=(num_gaussians, num_views))
    overlap = (membership.T @ membership).tocoo()  # [M, M] shared Gaussians
    seen_by = np.asarray((membership.T @ seen).todense())  # [M, V] Gaussians of mask a that view v sees
    views = np.asarray(mask_view, np.int64)
    a, b, shared = overlap.row, overlap.col, overlap.data
    other = views[a] != views[b]
    a, b, shared = a[other], b[other], shared[other]
    union = seen_by[a, views[b]] + seen_by[b, views[a]] - shared
    linked = shared >= min_iou * np.maximum(union, 1e-12)
    graph = sparse.csr_matrix((np.ones(int(linked.sum())), (a[linked], b[linked])), shape=(num_masks, num_masks))
    count, labels = connected_components(graph, directed=False)
    return labels.astype(np.int64), int(count)


def instance_features(
    assignments: Sequence[np.ndarray], mask_instance: np.ndarray, num_instances: int, total: Tensor, dim: int,
    seed: int = 0,
) -> Tensor:  # fmt: skip
    """[N, dim] per-Gaussian instance features (module docstring) on the device of `total` [N] (summed weights; only
    its length and device are used)."""
    num_gaussians = total.shape[0]
    if num_instances == 0:
        return total.new_zeros(num_gaussians, dim)
    generator = torch.Generator().manual_seed(seed)
    codes = torch.nn.functional.normalize(torch.randn(num_instances, dim, generator=generator, dtype=torch.float64),
                                          dim=-1)  # fmt: skip
    pairs = np.concatenate(list(assignments)) if len(assignments) else np.zeros((0, 3))
    gaussians = pairs[:, 0].astype(np.int64)
    instances = mask_instance[pairs[:, 1].astype(np.int64)]
    votes = sparse.csr_matrix((pairs[:, 2], (gaussians, instances)), shape=(num_gaussians, num_instances))
    best = np.asarray(votes.argmax(axis=1)).reshape(-1)
    voted = np.asarray(votes.max(axis=1).todense()).reshape(-1) > 0
    features = torch.where(torch.from_numpy(voted)[:, None], codes[torch.from_numpy(best)], 0.0)
    return features.float().to(total.device)


def instance_sizes(assignments: List[np.ndarray], mask_instance: np.ndarray, num_instances: int) -> np.ndarray:
    """[G] distinct Gaussians assigned to each instance (for the lift's record)."""
    if not assignments or num_instances == 0:
        return np.zeros(num_instances, np.int64)
    pairs = np.concatenate(assignments)
    keys = np.unique(pairs[:, 0].astype(np.int64) * num_instances + mask_instance[pairs[:, 1].astype(np.int64)])
    return np.bincount(keys % num_instances, minlength=num_instances)
