"""Answering a text query over decoded instances: LERF relevancy, the scale sweep, cluster selection (docs/method.md §6).

The text side (CLIP text encoder) and the per-Gaussian language embeddings come from elsewhere; everything here
takes unit-norm embeddings as tensors. ``N`` Gaussians, ``D`` CLIP dimension, ``Q`` queries, ``M`` canonical
negatives, ``P`` negative prompts, ``K`` clusters.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List, Literal, NamedTuple, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from ilov3splat_ns.query.selection import RelevancyInputError, SelectionConfig

CANONICAL_NEGATIVES = ("object", "things", "stuff", "texture")
"""LERF's canonical negative phrases, encoded with the same CLIP text encoder as the query."""

DEFAULT_TEMPERATURE = 0.1
"""Softmax temperature of the LERF relevancy (LERF multiplies the cosine similarities by 10)."""


def default_scales() -> Tensor:
    """[20] the authors' sweep: 20 tile fractions evenly spaced over [0.05, 0.5]."""
    return torch.linspace(0.05, 0.5, 20)


# ----------------------------------------------------------------------------------------------------------------
# Relevancy


def lerf_relevancy(
    embeddings: Tensor, positive: Tensor, negatives: Tensor, temperature: float = DEFAULT_TEMPERATURE
) -> Tensor:
    """LERF relevancy of each embedding to the query.

    rel(φ) = min_j exp(q·φ/τ) / (exp(q·φ/τ) + exp(n_j·φ/τ)), i.e. the query's probability in a two-way softmax
    against each canonical negative, taking the worst negative. 0.5 means "as close to the query as to the
    closest negative". Inputs are re-normalised (cheap, and a caller's unnormalised embedding would otherwise
    change the temperature silently). Returns float32 (float64 for float64 embeddings).

    Args:
        embeddings: [N, D] per-Gaussian (or per-pixel) language embeddings.
        positive: [D] one query, or [Q, D] several.
        negatives: [M, D] canonical negatives, M ≥ 1.
        temperature: τ.

    Returns:
        [N] (one query) or [Q, N] relevancy in (0, 1).
    """
    if embeddings.ndim != 2:
        raise RelevancyInputError(f"`embeddings` must be [N, D], got {tuple(embeddings.shape)}.")
    dim = embeddings.shape[1]
    if positive.ndim not in (1, 2) or positive.shape[-1] != dim:
        raise RelevancyInputError(
            f"`positive` must be [D] or [Q, D] with D={dim}, got {tuple(positive.shape)}; "
            f"encode the query with the same CLIP model as the embeddings."
        )
    if negatives.ndim != 2 or negatives.shape[0] < 1 or negatives.shape[1] != dim:
        raise RelevancyInputError(
            f"`negatives` must be [M, D] with M ≥ 1 and D={dim}, got {tuple(negatives.shape)}; "
            f"encode CANONICAL_NEGATIVES with the CLIP text encoder."
        )
    single = positive.ndim == 1
    phi = embeddings if embeddings.dtype in (torch.float32, torch.float64) else embeddings.float()
    queries = F.normalize(positive.to(phi).reshape(-1, dim), dim=-1)
    negs = F.normalize(negatives.to(phi), dim=-1)
    # One pass over the [N, D] embeddings for queries and negatives together; the embeddings' norms divide the
    # [Q + M, N] result instead of a normalised [N, D] copy (1M × 512 floats is 2 GB).
    sims = torch.cat([queries, negs]) @ phi.T
    sims = sims / torch.linalg.vector_norm(phi, dim=-1).clamp_min(1e-12)
    positive_sim, negative_sim = sims[: queries.shape[0]], sims[queries.shape[0] :]  # [Q, N], [M, N]
    # The two-way softmax is sigmoid((q·φ − n·φ)/τ); it is decreasing in n·φ, so the min over negatives is
    # reached at the most similar negative: one [Q, N] sigmoid instead of [Q, M, N].
    relevancy = torch.sigmoid((positive_sim - negative_sim.amax(dim=0, keepdim=True)) / temperature)
    return relevancy[0] if single else relevancy


class ClusterIndex(NamedTuple):
    """Grouping of N Gaussians into clusters, computed once and reused for every query / scale."""

    cluster_ids: Tensor
    """[K] sorted cluster ids (≥ 0) present."""
    members: Tensor
    """[n] int64 indices of the non-noise Gaussians."""
    inverse: Tensor
    """[n] int64 position in cluster_ids of each member."""
    counts: Tensor
    """[K] int64 Gaussians per cluster."""
    num_points: int
    """N."""


def cluster_index(labels: Tensor) -> ClusterIndex:
    """Group the Gaussians by label (-1 = noise, left out)."""
    if labels.ndim != 1:
        raise RelevancyInputError(f"`labels` must be [N], got {tuple(labels.shape)}.")
    labels = labels.long()
    members = torch.nonzero(labels >= 0, as_tuple=False).reshape(-1)
    member_labels = labels[members]
    if member_labels.numel() and int(member_labels.max()) < 4 * labels.shape[0] + 1024:
        # Compact ids (the clustering's 0..K-1): a bincount instead of torch.unique's sort, ~10× faster on CPU.
        present = torch.bincount(member_labels) > 0
        cluster_ids = torch.nonzero(present, as_tuple=False).reshape(-1)
        inverse = (torch.cumsum(present.long(), 0) - 1)[member_labels]
    else:
        cluster_ids, inverse = torch.unique(member_labels, return_inverse=True)
    counts = torch.bincount(inverse, minlength=cluster_ids.shape[0])
    return ClusterIndex(cluster_ids, members, inverse, counts, int(labels.shape[0]))


def cluster_mean_relevancy(
    relevancy: Tensor, labels: Union[Tensor, ClusterIndex], weights: Optional[Tensor] = None
) -> Tuple[Tensor, Tensor]:
    """Mean relevancy of every cluster.

    Args:
        relevancy: [N] or [..., N] (e.g. [Q, N], [Q, P, N]).
        labels: [N] int cluster id per Gaussian, -1 = noise (ignored), or its :func:`cluster_index`.
        weights: [N] weight of each point in its cluster's mean (e.g. the Gaussians an object of a map stands
            for); None: every point counts once.

    Returns:
        cluster_ids [K] (sorted, the ids ≥ 0 present in labels), means [..., K] (same leading shape as relevancy).
    """
    index = labels if isinstance(labels, ClusterIndex) else cluster_index(labels)
    if relevancy.shape[-1] != index.num_points:
        raise RelevancyInputError(
            f"`labels` must be [N] with N = relevancy.shape[-1] = {relevancy.shape[-1]}, got N={index.num_points}."
        )
    if weights is not None and tuple(weights.shape) != (index.num_points,):
        raise RelevancyInputError(f"`weights` must be [N] with N={index.num_points}, got {tuple(weights.shape)}.")
    device = relevancy.device
    lead = relevancy.shape[:-1]
    num_clusters = index.cluster_ids.shape[0]
    members, inverse = index.members.to(device), index.inverse.to(device)
    flat = relevancy.reshape(-1, relevancy.shape[-1]).float().index_select(1, members)
    if weights is None:
        totals = index.counts.to(device).clamp_min(1)
    else:
        member_weights = weights.to(device).float()[members]
        flat = flat * member_weights
        totals = torch.zeros(num_clusters, device=device).index_add_(0, inverse, member_weights)
    sums = torch.zeros(flat.shape[0], num_clusters, device=device)
    sums.index_add_(1, inverse, flat)
    means = sums / totals
    return index.cluster_ids.to(device), means.reshape(*lead, num_clusters)


def keep_clusters(
    means: Tensor,
    negative_means: Optional[Tensor] = None,
    threshold: float = SelectionConfig.threshold,
    mode: str = "relative",
    min_score: float = 0.0,
) -> Tuple[Tensor, Tensor]:
    """Which clusters a query keeps, from their mean relevancy (steps 2-4 of :func:`select_instances`).

    Args:
        means: [Q, K] mean relevancy of each cluster to each query.
        negative_means: [Q, P, K] mean relevancy of each cluster to each negative prompt, or None.
        threshold, mode, min_score: as in :func:`select_instances`.

    Returns:
        kept [Q, K] bool, dropped_by_negative [Q, K] bool.
    """
    dropped = torch.zeros(means.shape, dtype=torch.bool, device=means.device)
    if negative_means is not None:
        dropped = (negative_means > means[:, None, :]).any(dim=1)
    eligible = ~dropped & (means >= min_score)
    masked = torch.where(eligible, means, torch.full_like(means, float("-inf")))
    if means.shape[-1]:
        best = masked.amax(dim=-1, keepdim=True)
    else:
        best = torch.full((means.shape[0], 1), float("-inf"), device=means.device)
    bar = threshold * best if mode == "relative" else torch.full_like(best, threshold)
    return eligible & (means >= bar), dropped


def representative_indices(labels: Tensor, max_per_cluster: int = 256, seed: int = 0) -> Tensor:
    """Indices of at most ``max_per_cluster`` Gaussians of every cluster (noise excluded), sorted.

    The scale sweep scores scales by cluster means, which a few hundred Gaussians per cluster estimate well; on
    these the decoder runs 20 times instead of over every Gaussian:
    ``idx = representative_indices(labels)``, sweep with ``embed_fn = lambda s: decode(codes[idx], s)`` and
    ``labels[idx]``, then one full decode at the chosen scale. Deterministic for a given seed.

    Args:
        labels: [N] cluster ids, -1 = noise.
        max_per_cluster: cap per cluster.
        seed: seed of the random pick inside clusters larger than the cap.

    Returns:
        [n] int64 indices into the N Gaussians.
    """
    if labels.ndim != 1:
        raise RelevancyInputError(f"`labels` must be [N], got {tuple(labels.shape)}.")
    valid = torch.nonzero(labels >= 0, as_tuple=False).reshape(-1)
    if valid.numel() == 0:
        return valid
    gen = torch.Generator().manual_seed(seed)
    keys = torch.rand(valid.shape[0], generator=gen).to(labels.device)
    # Sort by (cluster, random key) and keep each cluster's first max_per_cluster rows.
    order = torch.argsort(keys, stable=True)
    order = order[torch.argsort(labels[valid][order], stable=True)]
    sorted_labels = labels[valid][order]
    _, counts = torch.unique_consecutive(sorted_labels, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(order.shape[0], device=labels.device) - torch.repeat_interleave(starts, counts)
    return torch.sort(valid[order[rank < max_per_cluster]]).values


# ----------------------------------------------------------------------------------------------------------------
# Scale sweep


class ScaleSweep(NamedTuple):
    """Output of :func:`best_scale_relevancy`; leading [Q] dims are absent for a single [D] query."""

    best_scale: Tensor
    """[] or [Q] the chosen scale per query."""
    relevancy: Tensor
    """[N] or [Q, N] relevancy at the chosen scale."""
    scale_scores: Tensor
    """[S] or [Q, S] score of every scale (mean relevancy of the top_k clusters)."""
    scales: Tensor
    """[S] scales tried."""
    negative_relevancy: Optional[Tensor]
    """[P, N] or [Q, P, N] relevancy of the negative prompts at each query's chosen scale, if any were given."""


def best_scale_relevancy(
    embed_fn: Callable[[float], Tensor],
    scales: Optional[Union[Sequence[float], Tensor]],
    positive: Tensor,
    negatives: Tensor,
    labels: Tensor,
    top_k: int = 1,
    temperature: float = DEFAULT_TEMPERATURE,
    negative_prompts: Optional[Tensor] = None,
) -> ScaleSweep:
    """Relevancy at the best of several scales (authors' settings: 20 scales over [0.05, 0.5]).

    Each scale is scored by the mean, over the ``top_k`` clusters of highest mean relevancy, of their mean
    relevancy (``top_k=1``: the best cluster's mean, the same number the relative threshold of
    :func:`select_instances` is taken against). Cluster means rather than the per-Gaussian maximum, because a
    single Gaussian's relevancy is noisy while the answer is a cluster. Ties go to the smaller scale.

    Args:
        embed_fn: scale → [N, D] per-Gaussian language embeddings at that scale (e.g. the scale-conditioned
            decoder applied to the Gaussians' codes). Called once per scale for all queries.
        scales: the scales to try; None = :func:`default_scales`.
        positive: [D] or [Q, D] query embeddings.
        negatives: [M, D] canonical negatives.
        labels: [N] stage-1 or instance labels (-1 noise) the clusters are taken from.
        top_k: clusters averaged into a scale's score.
        temperature: LERF softmax temperature.
        negative_prompts: [P, D] prompts to exclude, evaluated at each query's chosen scale for select_instances.
    """
    scales_t = default_scales() if scales is None else torch.as_tensor(scales, dtype=torch.float32).reshape(-1)
    if scales_t.numel() == 0:
        raise RelevancyInputError("`scales` is empty; pass None for the default 20 scales.")
    if top_k < 1:
        raise RelevancyInputError(f"`top_k` must be ≥ 1, got {top_k}.")
    single = positive.ndim == 1
    best_score: Optional[Tensor] = None
    best_rel: Optional[Tensor] = None
    best_neg: Optional[Tensor] = None
    best_index: Optional[Tensor] = None
    scores: List[Tensor] = []
    index = cluster_index(labels)
    for s_index, scale in enumerate(scales_t.tolist()):
        embeddings = embed_fn(scale)
        rel = lerf_relevancy(embeddings, positive.reshape(-1, positive.shape[-1]), negatives, temperature)  # [Q, N]
        _, means = cluster_mean_relevancy(rel, index)  # [Q, K]
        if means.shape[-1] == 0:
            score = torch.zeros(rel.shape[0], device=rel.device)
        else:
            score = means.topk(min(top_k, means.shape[-1]), dim=-1).values.mean(dim=-1)
        scores.append(score)
        neg = None
        if negative_prompts is not None:
            prompts = negative_prompts.reshape(-1, negative_prompts.shape[-1])
            neg = lerf_relevancy(embeddings, prompts, negatives, temperature)  # [P, N]
        if best_score is None:
            best_score, best_rel = score, rel
            best_index = torch.zeros_like(score, dtype=torch.long)
            best_neg = None if neg is None else neg[None].expand(rel.shape[0], -1, -1).clone()
        else:
            better = score > best_score  # strict: ties keep the smaller (earlier) scale
            best_score = torch.where(better, score, best_score)
            best_rel = torch.where(better[:, None], rel, best_rel)
            best_index = torch.where(better, torch.full_like(best_index, s_index), best_index)
            if neg is not None and best_neg is not None:
                best_neg = torch.where(better[:, None, None], neg[None], best_neg)
    assert best_rel is not None and best_index is not None
    score_table = torch.stack(scores, dim=-1)  # [Q, S]
    best_scale = scales_t.to(best_index.device)[best_index]
    if single:
        return ScaleSweep(
            best_scale[0], best_rel[0], score_table[0], scales_t, None if best_neg is None else best_neg[0]
        )
    return ScaleSweep(best_scale, best_rel, score_table, scales_t, best_neg)


# ----------------------------------------------------------------------------------------------------------------
# Selection


@dataclass
class Instance:
    """One selected instance."""

    id: int
    """Instance (cluster) label."""
    gaussian_indices: Tensor
    """[n] int64 indices of its Gaussians."""
    score: float
    """Mean relevancy of its Gaussians to the query."""
    centroid: Optional[Tensor] = None
    """[3] mean position (None when positions were not given)."""
    bbox: Optional[Tensor] = None
    """[2, 3] axis-aligned box: row 0 min, row 1 max (None when positions were not given)."""


@dataclass
class Selection:
    """Answer to one query: the kept instances and how every cluster scored."""

    instances: List[Instance]
    """Kept instances, highest score first; empty when nothing matched."""
    mask: Tensor
    """[N] bool, True on the Gaussians of the kept instances."""
    cluster_ids: Tensor
    """[K] the cluster ids that were scored (stage-1 ids when semantic_labels was given, else instance ids)."""
    cluster_scores: Tensor
    """[K] mean relevancy per scored cluster."""
    kept: Tensor
    """[K] bool, scored clusters that passed the threshold."""
    dropped_by_negative: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    """[K] bool, clusters removed because a negative prompt matched them better than the query."""

    @property
    def is_empty(self) -> bool:
        """True when no instance was kept."""
        return len(self.instances) == 0

    @property
    def gaussian_indices(self) -> Tensor:
        """[n] int64 indices of all kept Gaussians."""
        return torch.nonzero(self.mask, as_tuple=False).reshape(-1)


def _check_selection_inputs(
    relevancy: Tensor,
    labels: Tensor,
    negative_relevancy: Optional[Tensor],
    positions: Optional[Tensor],
    semantic_labels: Optional[Tensor],
    mode: str,
) -> None:
    if relevancy.ndim not in (1, 2):
        raise RelevancyInputError(f"`relevancy` must be [N] or [Q, N], got {tuple(relevancy.shape)}.")
    n = relevancy.shape[-1]
    if labels.ndim != 1 or labels.shape[0] != n:
        raise RelevancyInputError(f"`labels` must be [N] with N={n}, got {tuple(labels.shape)}.")
    if semantic_labels is not None and tuple(semantic_labels.shape) != (n,):
        raise RelevancyInputError(f"`semantic_labels` must be [N] with N={n}, got {tuple(semantic_labels.shape)}.")
    if positions is not None and tuple(positions.shape) != (n, 3):
        raise RelevancyInputError(f"`positions` must be [N, 3] with N={n}, got {tuple(positions.shape)}.")
    if negative_relevancy is not None:
        per_query = (
            negative_relevancy.ndim == 3 and relevancy.ndim == 2 and negative_relevancy.shape[0] == relevancy.shape[0]
        )
        ok = negative_relevancy.shape[-1] == n and (negative_relevancy.ndim in (1, 2) or per_query)
        if not ok:
            raise RelevancyInputError(
                f"`negative_relevancy` must be [N], [P, N] (shared by all queries) or [Q, P, N] "
                f"with N={n}, got {tuple(negative_relevancy.shape)}."
            )
    if mode not in ("relative", "absolute"):
        raise RelevancyInputError(f"`mode` must be 'relative' or 'absolute', got {mode!r}.")


def select_instances(
    relevancy: Tensor,
    labels: Tensor,
    threshold: float = SelectionConfig.threshold,
    mode: Literal["relative", "absolute"] = "relative",
    negative_relevancy: Optional[Tensor] = None,
    positions: Optional[Tensor] = None,
    semantic_labels: Optional[Tensor] = None,
    min_score: float = 0.0,
    instance_boxes: Optional[Tuple[Tensor, Tensor, Tensor]] = None,
) -> Union[Selection, List[Selection]]:
    """Keep the clusters whose mean relevancy passes the threshold (docs/method.md §6).

    Per query:
    1. mean relevancy per cluster (noise -1 ignored);
    2. negative prompts: a cluster is dropped when its mean relevancy to any negative prompt exceeds its mean
       relevancy to the query ("chair" with negative "armchair" drops the armchair, keeps the chairs);
    3. clusters below ``min_score`` are not eligible (default 0: the authors always return the best cluster;
       0.5 would demand clusters closer to the query than to the canonical negatives on average);
    4. kept: mean ≥ threshold × best eligible mean ("relative", the authors' settings) or mean ≥ threshold
       ("absolute"). No eligible cluster (or none passing an absolute threshold) gives an empty selection.

    With ``semantic_labels`` the clusters are scored and kept at stage-1 level and every instance of a kept
    stage-1 cluster is returned (the paper's order: score, keep, then split spatially). Without it the instances
    in ``labels`` are scored directly.

    Args:
        relevancy: [N] or [Q, N] LERF relevancy (see :func:`lerf_relevancy`).
        labels: [N] instance labels, -1 = noise.
        threshold: τ.
        mode: "relative" or "absolute".
        negative_relevancy: [N] one negative prompt, [P, N] prompts shared by all queries, or [Q, P, N]; computed
            like ``relevancy`` (same canonical negatives and scale).
        positions: [N, 3] Gaussian means, for the instances' centroid and box.
        semantic_labels: [N] stage-1 labels (each instance lies in one stage-1 cluster), or None.
        min_score: eligibility floor on a cluster's mean relevancy.
        instance_boxes: (centroids [K, 3], bbox_min [K, 3], bbox_max [K, 3]) per instance id, as the clustering
            computed them (`InstanceLabels`); used instead of recomputing them from `positions`.

    Returns:
        One :class:`Selection` for [N] relevancy, a list of Q for [Q, N].
    """
    _check_selection_inputs(relevancy, labels, negative_relevancy, positions, semantic_labels, mode)
    single = relevancy.ndim == 1
    rel = relevancy.reshape(-1, relevancy.shape[-1]).float()
    num_queries, num_points = rel.shape
    device = rel.device
    labels = labels.to(device).long()
    groups = labels if semantic_labels is None else semantic_labels.to(device).long()

    group_index = cluster_index(groups)
    instance_index = group_index if semantic_labels is None else cluster_index(labels)
    group_ids, group_means = cluster_mean_relevancy(rel, group_index)  # [K], [Q, K]
    instance_ids, instance_means = cluster_mean_relevancy(rel, instance_index)
    num_groups = group_ids.shape[0]

    neg_means = None
    if negative_relevancy is not None:
        neg = negative_relevancy.to(device).float()
        if neg.ndim == 1:
            neg = neg[None]
        if neg.ndim == 2:
            neg = neg[None].expand(num_queries, -1, -1)
        _, neg_means = cluster_mean_relevancy(neg, group_index)  # [Q, P, K]
    kept, dropped = keep_clusters(group_means, neg_means, threshold, mode, min_score)

    # Gaussian indices per instance, grouped once for all queries by a sort.
    members = instance_index.members.to(device)
    order = members[torch.argsort(instance_index.inverse.to(device), stable=True)]
    counts = instance_index.counts.to(device)
    starts = torch.cumsum(counts, 0) - counts
    if semantic_labels is not None and instance_ids.numel():
        # Stage-1 cluster of each instance (its first Gaussian's), as a position in group_ids; an instance on
        # stage-1 noise (not produced by cluster_instances) points past the end, at a never-kept column.
        first_semantic = groups[order[starts]]
        position = torch.searchsorted(group_ids, first_semantic).clamp_max(max(num_groups - 1, 0))
        if num_groups:
            found = (first_semantic >= 0) & (group_ids[position] == first_semantic)
        else:
            found = torch.zeros_like(first_semantic, dtype=torch.bool)
        instance_group = torch.where(found, position, torch.full_like(position, num_groups))
    else:
        instance_group = torch.arange(instance_ids.shape[0], device=device)
    kept_padded = torch.cat([kept, torch.zeros(num_queries, 1, dtype=torch.bool, device=device)], dim=1)

    selections: List[Selection] = []
    for q in range(num_queries):
        kept_instances = torch.nonzero(kept_padded[q][instance_group], as_tuple=False).reshape(-1)
        by_score = torch.argsort(instance_means[q, kept_instances], descending=True, stable=True)
        kept_instances = kept_instances[by_score]
        records: List[Instance] = []
        mask = torch.zeros(num_points, dtype=torch.bool, device=device)
        for k in kept_instances.tolist():
            indices = order[starts[k] : starts[k] + counts[k]]
            mask[indices] = True
            centroid = bbox = None
            if instance_boxes is not None:
                label = int(instance_ids[k])
                centroid = instance_boxes[0][label].float()
                bbox = torch.stack([instance_boxes[1][label], instance_boxes[2][label]])
            elif positions is not None:
                pts = positions[indices.to(positions.device)]
                centroid = pts.float().mean(dim=0)
                bbox = torch.stack([pts.amin(dim=0), pts.amax(dim=0)])
            records.append(
                Instance(
                    id=int(instance_ids[k]),
                    gaussian_indices=indices,
                    score=float(instance_means[q, k]),
                    centroid=centroid,
                    bbox=bbox,
                )
            )
        selections.append(
            Selection(
                instances=records,
                mask=mask,
                cluster_ids=group_ids,
                cluster_scores=group_means[q],
                kept=kept[q],
                dropped_by_negative=dropped[q],
            )
        )
    return selections[0] if single else selections
