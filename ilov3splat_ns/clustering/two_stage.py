"""Decoding instances from the per-Gaussian instance features (docs/method.md §6, stages 1 and 2).

Stage 1 clusters the instance features ``f_inst`` with HDBSCAN (the "semantic" clusters). Stage 2 runs DBSCAN over
the 3D means of each stage-1 cluster, so that two objects with the same features but apart in space (several chairs)
become separate instances; DBSCAN noise is dropped. See docs/instances.md for the reduction used on large scenes and
the choice of the DBSCAN radius.

Everything here takes plain arrays: ``torch.Tensor`` (CPU or CUDA) or ``numpy.ndarray``. Outputs are tensors on the
device of ``instance_features``.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass
from typing import Dict, Literal, Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.clustering.saved import InstanceLabels
from ilov3splat_ns.errors import Ilov3SplatError

ArrayLike = Union[Tensor, np.ndarray]

NOISE = -1
"""Label of Gaussians that belong to no cluster / instance."""


class ClusteringInputError(Ilov3SplatError):
    """The clustering received arrays of the wrong shape / values, or a backend that is not installed."""


@dataclass
class ClusteringConfig:
    """Stage-1 HDBSCAN, the large-scene reduction and stage-2 DBSCAN (docs/method.md §6)."""

    min_cluster_size: int = 50
    """HDBSCAN: fewest Gaussians that form a stage-1 cluster (authors' settings 50; paper: 20-100 by scene)."""
    min_samples: Optional[int] = None
    """HDBSCAN core-distance neighbours, the point itself not counted (as cuML); None = min_cluster_size."""
    backend: Literal["auto", "cuml", "hdbscan", "sklearn"] = "auto"
    """HDBSCAN library; auto: cuML if importable and features on CUDA, else hdbscan if importable, else sklearn."""
    num_jobs: int = 2
    """CPU threads for core distances and nearest-neighbour queries (-1: all cores)."""
    max_points: int = 100_000
    """Above this many Gaussians, both stages run on a subsample this big; the rest is assigned by nearest neighbour."""
    min_opacity: float = 0.05
    """Reduction: Gaussians below this opacity stay out of the subsample (they are still assigned a label)."""
    stage1_points: int = 20_000
    """Stage-1 HDBSCAN runs on an opacity-weighted sample this big of the Gaussians kept for stage 2 (without cuML);
    every other Gaussian takes the cluster of its nearest sampled one in feature space (on the GPU for CUDA input).
    HDBSCAN's cost grows faster than linearly, so this bounds it (100k: ~11 s, 20k: ~1 s); 0 = no sampling."""
    assign_references: int = 25_000
    """Reduction on CPU: subsample Gaussians the rest is matched against (KD-tree cost; CUDA uses all of them)."""
    seed: int = 0
    """Seed of the subsample (same seed and input, same labels)."""
    spatial_refine: bool = True
    """Stage-2 DBSCAN split (project default on; the authors' published defaults leave it off; paper: +9.9 mIoU)."""
    spatial_eps: Optional[float] = None
    """DBSCAN radius in scene units for every cluster; None: per cluster from its density (spatial_core_fraction)."""
    spatial_core_fraction: float = 0.95
    """Automatic radius: smallest one at which this fraction of a cluster's Gaussians are DBSCAN core points."""
    spatial_eps_factor: float = 1.0
    """Multiplier on the automatic radius (> 1 merges more, < 1 splits more)."""
    spatial_min_samples: int = 10
    """DBSCAN: Gaussians within spatial_eps (the point itself included) that make a core point."""
    min_instance_size: int = 25
    """Stage-2 pieces with fewer Gaussians become noise (floaters, slivers split off an object); 0 keeps all."""
    merge_fragments: bool = True
    """Fragments: an instance whose features and 3D neighbourhood agree with a larger one is merged into it
    (docs/instances.md, "Fragments")."""
    fragment_reach: float = 2.0
    """Fragment merge, 3D: the two instances touch, a Gaussian of one within this many DBSCAN radii (the larger of
    their stage-1 clusters') of one of the other."""
    fragment_feature_quantile: float = 0.95
    """Fragment merge, features: the lighter instance's mean feature lies within this quantile of the heavier one's
    distances of its own Gaussians' features from their mean (inside its feature cloud)."""
    fragment_mass_ratio: float = 0.5
    """Fragment merge: only an instance lighter than this fraction of the other merges into it."""
    min_instance_fraction: float = 0.1
    """After the merge, instances whose opacity mass (Gaussian count without opacities) is below this fraction of
    the median instance's become noise: scene-relative, where min_instance_size is absolute; 0 keeps all."""
    gpu_chunk_elements: int = 1 << 27
    """CUDA nearest-neighbour search in feature space: distance-matrix entries per chunk (2^27 float64 = 1 GiB)."""


# ----------------------------------------------------------------------------------------------------------------
# Input handling


def _to_numpy(name: str, array: ArrayLike, dtype) -> np.ndarray:
    if isinstance(array, Tensor):
        array = array.detach().cpu().numpy()
    elif not isinstance(array, np.ndarray):
        raise ClusteringInputError(f"`{name}` must be a torch.Tensor or numpy.ndarray, got {type(array).__name__}.")
    return np.ascontiguousarray(array, dtype=dtype)


def _check_inputs(features: np.ndarray, positions: np.ndarray, opacities: Optional[np.ndarray]) -> None:
    where = "clustering"
    if features.ndim != 2:
        raise ClusteringInputError(f"{where}: `instance_features` must be [N, D], got {features.shape}.")
    n = features.shape[0]
    if positions.shape != (n, 3):
        raise ClusteringInputError(
            f"{where}: `positions` must be [N, 3] with N={n} (one mean per Gaussian), got {positions.shape}."
        )
    if not (np.isfinite(features).all() and np.isfinite(positions).all()):
        raise ClusteringInputError(
            f"{where}: `instance_features` / `positions` hold NaN or Inf; drop those Gaussians first "
            f"(mask = isfinite(...).all(-1))."
        )
    if opacities is not None:
        if opacities.shape != (n,):
            raise ClusteringInputError(f"{where}: `opacities` must be [N] with N={n}, got {opacities.shape}.")
        if n and (opacities.min() < 0.0 or opacities.max() > 1.0 or not np.isfinite(opacities).all()):
            raise ClusteringInputError(
                f"{where}: `opacities` must be in [0, 1]; pass torch.sigmoid(model.opacities), not the logits."
            )


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def resolve_backend(backend: str, on_cuda: bool) -> str:
    """The HDBSCAN implementation ``backend`` stands for on this machine (see ClusteringConfig.backend)."""
    where = "clustering"
    if backend == "auto":
        if on_cuda and _importable("cuml"):
            return "cuml"
        return "hdbscan" if _importable("hdbscan") else "sklearn"
    if backend == "cuml" and not _importable("cuml"):
        raise ClusteringInputError(
            f"{where}: backend='cuml' needs RAPIDS cuML (pip install cuml-cu12 from pypi.nvidia.com); "
            f"or use backend='auto'."
        )
    if backend == "hdbscan" and not _importable("hdbscan"):
        raise ClusteringInputError(f"{where}: backend='hdbscan' needs `pip install hdbscan`; or use backend='auto'.")
    if backend not in ("cuml", "hdbscan", "sklearn"):
        raise ClusteringInputError(f"{where}: unknown backend {backend!r}; use 'auto', 'cuml', 'hdbscan' or 'sklearn'.")
    return backend


# ----------------------------------------------------------------------------------------------------------------
# Small array helpers


def relabel_by_first_index(labels: np.ndarray) -> np.ndarray:
    """Renumber the non-negative labels 0..K-1 in order of their first occurrence; -1 stays -1.

    Makes the labelling canonical: two label arrays describing the same partition become equal arrays.
    """
    out = np.full(labels.shape, NOISE, dtype=np.int64)
    valid = labels >= 0
    if not valid.any():
        return out
    _, first, inverse = np.unique(labels[valid], return_index=True, return_inverse=True)
    rank = np.empty(first.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.shape[0])
    out[valid] = rank[inverse.reshape(-1)]
    return out


def nearest_neighbors(
    queries: ArrayLike,
    references: ArrayLike,
    max_distance: Optional[float] = None,
    num_jobs: int = 2,
    chunk_elements: int = 1 << 27,
    method: Literal["auto", "kdtree", "matmul"] = "auto",
) -> Tuple[np.ndarray, np.ndarray]:
    """Index of the nearest reference point of each query point (exact, Euclidean).

    ``method`` "kdtree": a SciPy KD-tree on the CPU. "matmul": chunked distance matrices by matrix products on the
    tensors' device (:func:`_nearest_by_matmul`; exact, see there). "auto": matmul for CUDA tensors, else the
    KD-tree.

    Args:
        queries: [Q, D].
        references: [R, D], R ≥ 1.
        max_distance: queries with no reference within this distance get index -1.
        num_jobs: KD-tree query threads.
        chunk_elements: matmul path, distance-matrix entries computed at once (float64: 2^27 = 1 GiB).
        method: see above.

    Returns:
        indices [Q] int64 (-1 where none within max_distance), distances [Q] float64 (inf there).
    """
    if method not in ("auto", "kdtree", "matmul"):
        raise ClusteringInputError(f"nearest_neighbors: unknown method {method!r}; use 'auto', 'kdtree' or 'matmul'.")
    if method == "auto":
        method = "matmul" if isinstance(queries, Tensor) and queries.is_cuda else "kdtree"
    if method == "matmul":
        device = queries.device if isinstance(queries, Tensor) else torch.device("cpu")
        query_t = queries if isinstance(queries, Tensor) else torch.from_numpy(np.asarray(queries))
        refs_t = references if isinstance(references, Tensor) else torch.from_numpy(np.asarray(references))
        index_t, dist_sq = _nearest_by_matmul(query_t.to(device), refs_t.to(device), chunk_elements)
        indices = index_t.cpu().numpy().astype(np.int64)
        distances = np.sqrt(dist_sq.cpu().numpy())
        if max_distance is not None:
            far = distances > max_distance
            indices[far] = NOISE
            distances[far] = np.inf
        return indices, distances

    from scipy.spatial import cKDTree

    query_np = _to_numpy("queries", queries, np.float64)
    ref_np = _to_numpy("references", references, np.float64)
    tree = cKDTree(ref_np)
    bound = np.inf if max_distance is None else max_distance * (1.0 + 1e-12)
    distances, indices = tree.query(query_np, k=1, distance_upper_bound=bound, workers=num_jobs)
    indices = indices.astype(np.int64)
    indices[~np.isfinite(distances)] = NOISE
    return indices, distances


def _nearest_by_matmul(
    queries: Tensor, references: Tensor, chunk_elements: int = 1 << 27, candidates: int = 8
) -> Tuple[Tensor, Tensor]:
    """Exact nearest reference of each query from matrix products, on the tensors' device.

    torch.cdist's difference-based CUDA kernel handles ~1e9 pairs/s (2 s for 80k x 20k in 8-d on an H100, minutes
    for the 1M-Gaussian reduction), while |q|^2 + |r|^2 - 2 q.r is one GEMM. In float64 and centred on the
    references' mean the expansion's rounding error is bounded by tol below; the ``candidates`` smallest expanded
    distances are recomputed exactly from differences, and a row whose k-th candidate lies within tol of its best
    exact distance (only near-exact ties, e.g. duplicated references) is searched exhaustively by differences, so
    the result is the exact nearest neighbour (ties between equidistant references may resolve differently
    from a KD-tree). Float64 GEMMs are fast on data-centre GPUs (H100: ~50 TFLOP/s), 1/32-1/64 of float32 on
    consumer cards, still well under a second per million queries in 8-d.

    Args:
        queries: [Q, D].
        references: [R, D], R >= 1.
        chunk_elements: distance-matrix entries per chunk.
        candidates: expanded-distance candidates re-checked exactly per query.

    Returns:
        indices [Q] int64 into references, squared distances [Q] float64.
    """
    refs = references.detach().to(torch.float64)
    centre = refs.mean(dim=0)
    refs = refs - centre
    ref_sq = (refs * refs).sum(dim=1)
    num_refs, dim = refs.shape
    k = min(candidates, num_refs)
    # |fl(expansion) - exact| <= gamma_{D+2} (|q|^2 + |r|^2 + 2|q||r|) <= 2 gamma_{D+2} (|q|^2 + |r|^2), plus the
    # exact recomputation's own rounding; a factor 4 over that as margin.
    unit = torch.finfo(torch.float64).eps / 2
    tol_scale = 8.0 * (dim + 4) * unit
    max_ref_sq = ref_sq.max()
    rows = max(1, chunk_elements // num_refs)
    exhaustive_rows = max(1, chunk_elements // max(1, num_refs * dim))
    index_parts, dist_parts = [], []
    for start in range(0, queries.shape[0], rows):
        q = queries[start : start + rows].detach().to(torch.float64) - centre
        q_sq = (q * q).sum(dim=1)
        expanded = torch.addmm(ref_sq[None, :], q, refs.T, alpha=-2.0).add_(q_sq[:, None])
        cand_dist, cand_index = torch.topk(expanded, k, dim=1, largest=False, sorted=True)
        del expanded
        diff = q[:, None, :] - refs[cand_index]
        exact = (diff * diff).sum(dim=-1)
        best_dist, best_pos = exact.min(dim=1)
        best_index = cand_index.gather(1, best_pos[:, None]).squeeze(1)
        if k < num_refs:
            tol = tol_scale * (q_sq + max_ref_sq)
            unsure = torch.nonzero(cand_dist[:, -1] - tol <= best_dist, as_tuple=False).reshape(-1)
            for sub in torch.split(unsure, exhaustive_rows):
                dq = q[sub][:, None, :] - refs[None]
                full = (dq * dq).sum(dim=-1)
                best_dist[sub], best_index[sub] = full.min(dim=1)
        index_parts.append(best_index)
        dist_parts.append(best_dist)
    if not index_parts:
        return torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.float64)
    return torch.cat(index_parts), torch.cat(dist_parts)


# ----------------------------------------------------------------------------------------------------------------
# Stage 1


def _run_hdbscan(features: np.ndarray, config: ClusteringConfig, backend: str) -> np.ndarray:
    """HDBSCAN labels [S] (-1 noise) of ``features`` [S, D] with the same parameters on every backend."""
    num_points = features.shape[0]
    min_samples = config.min_cluster_size if config.min_samples is None else config.min_samples
    if num_points <= max(min_samples + 1, config.min_cluster_size):
        # Too few points for one cluster; the libraries raise instead.
        return np.full(num_points, NOISE, dtype=np.int64)
    if backend == "cuml":
        from cuml.cluster import HDBSCAN as CumlHDBSCAN  # type: ignore[import-not-found]

        model = CumlHDBSCAN(min_cluster_size=config.min_cluster_size, min_samples=min_samples, output_type="numpy")
        labels = model.fit_predict(features.astype(np.float32))
    elif backend == "hdbscan":
        import hdbscan

        model = hdbscan.HDBSCAN(
            min_cluster_size=config.min_cluster_size,
            min_samples=min_samples,
            core_dist_n_jobs=config.num_jobs,
            approx_min_span_tree=False,  # exact, like scikit-learn (same cost here; approx changes ~2 % of labels)
        )
        labels = model.fit_predict(features)
    else:
        from sklearn.cluster import HDBSCAN as SklearnHDBSCAN

        # scikit-learn counts the point itself in min_samples, the other two do not.
        model = SklearnHDBSCAN(
            min_cluster_size=config.min_cluster_size,
            min_samples=min_samples + 1,
            n_jobs=config.num_jobs,
            copy=False,  # `features` is already a private copy
        )
        labels = model.fit_predict(features)
    return np.asarray(labels, dtype=np.int64)


def _reduction_indices(num_points: int, opacities: Optional[np.ndarray], config: ClusteringConfig) -> np.ndarray:
    """Sorted indices [S] of the Gaussians HDBSCAN / DBSCAN see (all of them up to max_points)."""
    if num_points <= config.max_points:
        return np.arange(num_points)
    candidates = np.arange(num_points)
    if opacities is not None:
        opaque = np.flatnonzero(opacities >= config.min_opacity)
        # A filter that leaves too few to form a cluster is ignored rather than returning all noise.
        if opaque.shape[0] > config.min_cluster_size:
            candidates = opaque
    if candidates.shape[0] <= config.max_points:
        return candidates
    rng = np.random.default_rng(config.seed)
    return np.sort(rng.choice(candidates, size=config.max_points, replace=False))


def _stage1_indices(sample: np.ndarray, opacities: Optional[np.ndarray], config: ClusteringConfig,
                    backend: str) -> np.ndarray:  # fmt: skip
    """Sorted indices [C] of the Gaussians stage-1 HDBSCAN sees: ``stage1_points`` of ``sample``, drawn without
    replacement with probability proportional to opacity (opaque Gaussians are the visible, well-trained ones),
    by Efraimidis-Spirakis keys -log(u) / w; all of ``sample`` when it is small enough or cuML runs stage 1."""
    if backend == "cuml" or config.stage1_points <= 0 or sample.shape[0] <= config.stage1_points:
        return sample
    rng = np.random.default_rng(config.seed + 2)
    weights = np.ones(sample.shape[0]) if opacities is None else np.maximum(opacities[sample], 1e-6)
    keys = -np.log(rng.random(sample.shape[0])) / weights
    return np.sort(sample[np.argpartition(keys, config.stage1_points)[: config.stage1_points]])


def _assign_features(features_np: np.ndarray, features: ArrayLike, core: np.ndarray, core_labels: np.ndarray,
                     rest: np.ndarray, config: ClusteringConfig) -> np.ndarray:  # fmt: skip
    """Stage-1 label of each Gaussian ``rest``: that of its nearest ``core`` Gaussian in feature space (exact on
    CUDA; on the CPU against at most ``assign_references`` of them)."""
    if isinstance(features, Tensor) and features.is_cuda:
        feats_t = features.detach()
        nearest, _ = nearest_neighbors(
            feats_t[torch.from_numpy(rest).to(feats_t.device)], feats_t[torch.from_numpy(core).to(feats_t.device)],
            chunk_elements=config.gpu_chunk_elements,
        )  # fmt: skip
        return core_labels[nearest]
    references = np.arange(core.shape[0])
    if core.shape[0] > config.assign_references:
        rng = np.random.default_rng(config.seed + 1)
        references = np.sort(rng.choice(core.shape[0], size=config.assign_references, replace=False))
    nearest, _ = nearest_neighbors(features_np[rest], features_np[core[references]], num_jobs=config.num_jobs)
    return core_labels[references][nearest]


# ----------------------------------------------------------------------------------------------------------------
# Stage 2


def _auto_spatial_eps(positions: np.ndarray, semantic: np.ndarray, config: ClusteringConfig) -> np.ndarray:
    """Per stage-1 cluster: the radius at which ``spatial_core_fraction`` of its Gaussians are DBSCAN core points.

    That is the ``spatial_core_fraction`` quantile, over the cluster, of the distance to the
    ``spatial_min_samples``-th nearest neighbour of the same cluster (the point itself counted first, as DBSCAN
    counts it), times ``spatial_eps_factor``. Density-adaptive: a sparse background object and a dense table top
    get their own radius, and at most 1 − core_fraction of a cluster can end up as noise.

    Returns:
        [C] radius per stage-1 cluster id 0..C-1 (inf for a cluster smaller than spatial_min_samples).
    """
    from scipy.spatial import cKDTree

    num_clusters = int(semantic.max()) + 1
    k = max(1, config.spatial_min_samples)
    extent = float(np.linalg.norm(positions.max(0) - positions.min(0)))
    # Along a 4th axis the clusters lie further apart than any two points of one cluster, so the neighbours found
    # in 4D are of the same cluster while there are enough of them: one KD-tree query, no loop over clusters.
    separation = 2.0 * extent + 1.0
    lifted = np.concatenate([positions, (semantic * separation)[:, None]], axis=1)
    distances, _ = cKDTree(lifted).query(lifted, k=min(k, positions.shape[0]), workers=config.num_jobs)
    kth = distances.reshape(positions.shape[0], -1)[:, -1]
    if k > positions.shape[0]:
        kth = np.full(positions.shape[0], np.inf)
    kth = np.where(kth < separation, kth, np.inf)
    # Quantile per cluster from one sort by (cluster, distance).
    order = np.lexsort((kth, semantic))
    counts = np.bincount(semantic, minlength=num_clusters)
    starts = np.cumsum(counts) - counts
    pick = starts + np.floor(config.spatial_core_fraction * np.maximum(counts - 1, 0)).astype(np.int64)
    eps = np.full(num_clusters, np.inf)
    present = counts > 0
    eps[present] = kth[order[pick[present]]] * config.spatial_eps_factor
    # Coincident Gaussians (radius 0) still need a positive radius for DBSCAN.
    floor = 1e-9 * max(extent, 1.0)
    return np.where(np.isfinite(eps), np.maximum(eps, floor), np.inf)


def _run_dbscan(points: np.ndarray, config: ClusteringConfig, use_cuml: bool) -> np.ndarray:
    """DBSCAN labels with radius 1 (the caller scaled ``points`` by each cluster's radius)."""
    if use_cuml:
        from cuml.cluster import DBSCAN as CumlDBSCAN  # type: ignore[import-not-found]

        model = CumlDBSCAN(eps=1.0, min_samples=config.spatial_min_samples, output_type="numpy")
        return np.asarray(model.fit_predict(points.astype(np.float32)), dtype=np.int64)
    from sklearn.cluster import DBSCAN

    model = DBSCAN(eps=1.0, min_samples=config.spatial_min_samples, n_jobs=config.num_jobs)
    return np.asarray(model.fit_predict(points), dtype=np.int64)


_LIFT = 4.0
"""Gap, in units of the cluster radius, between stage-1 clusters along the lifted 4th axis (> 1 = never linked)."""


def _lift(positions: np.ndarray, semantic: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """[n, 4]: positions divided by their cluster's radius, cluster id × _LIFT as a 4th coordinate."""
    return np.concatenate([positions / eps[semantic][:, None], (semantic * _LIFT)[:, None]], axis=1)


def _spatial_refine(
    positions: np.ndarray, semantic: np.ndarray, config: ClusteringConfig, use_cuml: bool
) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Stage-2 labels [S] (-1 noise) splitting each stage-1 cluster into its DBSCAN components, and the radii."""
    out = np.full(semantic.shape, NOISE, dtype=np.int64)
    clustered = np.flatnonzero(semantic >= 0)
    if clustered.shape[0] == 0:
        return out, None
    pos = positions[clustered]
    sem = semantic[clustered]
    if config.spatial_eps is not None:
        eps = np.full(int(sem.max()) + 1, float(config.spatial_eps))
    else:
        eps = _auto_spatial_eps(pos, sem, config)
    usable = np.isfinite(eps[sem])  # clusters too small for a core point stay noise
    # One DBSCAN for all clusters: scaled by their own radius, DBSCAN runs with radius 1, and the lifted 4th
    # coordinate keeps clusters ≥ _LIFT apart, so every component lies inside one stage-1 cluster.
    if usable.any():
        out[clustered[usable]] = _run_dbscan(_lift(pos[usable], sem[usable], eps), config, use_cuml)
    return out, eps


def _assign_spatial(
    query_pos: np.ndarray,
    query_sem: np.ndarray,
    ref_pos: np.ndarray,
    ref_sem: np.ndarray,
    ref_labels: np.ndarray,
    eps: np.ndarray,
    config: ClusteringConfig,
) -> np.ndarray:
    """Stage-2 label of each query Gaussian: that of its nearest subsample Gaussian of the same stage-1 cluster
    within the cluster's radius (-1 if none, as DBSCAN would call an isolated point noise)."""
    out = np.full(query_sem.shape, NOISE, dtype=np.int64)
    query_keep = np.flatnonzero((query_sem >= 0) & np.isfinite(eps[np.maximum(query_sem, 0)]))
    ref_keep = np.flatnonzero((ref_sem >= 0) & np.isfinite(eps[np.maximum(ref_sem, 0)]))
    if query_keep.shape[0] == 0 or ref_keep.shape[0] == 0:
        return out
    # A KD-tree on the CPU for every device: with the radius bound it visits a handful of nodes per query (0.95 s
    # for 900k queries on 2 cores), where a GPU distance matrix would hold 900k x 100k entries.
    nearest, _ = nearest_neighbors(
        _lift(query_pos[query_keep], query_sem[query_keep], eps),
        _lift(ref_pos[ref_keep], ref_sem[ref_keep], eps),
        max_distance=1.0,
        num_jobs=config.num_jobs,
        method="kdtree",
    )
    found = nearest >= 0
    out[query_keep[found]] = ref_labels[ref_keep[nearest[found]]]
    return out


# ----------------------------------------------------------------------------------------------------------------
# Fragments


def _instance_means(values: np.ndarray, labels: np.ndarray, num: int) -> np.ndarray:
    """[num, D] mean of values [n, D] per label 0..num-1 (labels [n] all >= 0)."""
    sums = np.zeros((num, values.shape[1]))
    np.add.at(sums, labels, values)
    return sums / np.maximum(np.bincount(labels, minlength=num), 1)[:, None]


def fragment_parents(
    features: np.ndarray,
    positions: np.ndarray,
    labels: np.ndarray,
    mass: np.ndarray,
    reach: np.ndarray,
    config: ClusteringConfig,
) -> np.ndarray:
    """The instance each instance is merged into (itself when none): the fragment merge of docs/instances.md.

    An instance A merges into an instance B when
      - A is light beside B: mass[A] < fragment_mass_ratio x mass[B] (two like objects side by side stay two);
      - they touch in 3D: some Gaussian of A lies within fragment_reach x the larger of their DBSCAN radii (``reach``
        holds that radius per instance) of a Gaussian of B; and
      - A's features agree with B's: A's mean feature lies inside B's feature cloud, within the
        fragment_feature_quantile quantile of the distances of B's own Gaussians' features from their mean.
    Of several such B, the nearest in feature space relative to its cloud. Lightest first, and each merge goes to
    B's own final instance, so a chain of fragments ends in the heaviest instance they belong to.

    Args:
        features: [n, D] instance features of the Gaussians that carry a label.
        positions: [n, 3] their means.
        labels: [n] their instance ids 0..K-1.
        mass: [K] opacity mass (or Gaussian count) per instance, over all Gaussians.
        reach: [K] a 3D length per instance (its stage-1 cluster's DBSCAN radius).
        config: the thresholds.

    Returns:
        [K] int64 parent id per instance (a root: parent[parent[k]] == parent[k]).
    """
    from scipy.spatial import cKDTree

    num = mass.shape[0]
    parent = np.arange(num)
    if num < 2 or labels.shape[0] < 2:
        return parent
    centres = _instance_means(features, labels, num)
    distance = np.linalg.norm(features - centres[labels], axis=1)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(num + 1))
    members = [order[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    cloud = np.array([np.quantile(distance[m], config.fragment_feature_quantile) if m.shape[0] else 0.0
                      for m in members])  # fmt: skip
    lower = np.array([positions[m].min(0) if m.shape[0] else np.full(3, np.inf) for m in members])
    upper = np.array([positions[m].max(0) if m.shape[0] else np.full(3, -np.inf) for m in members])
    trees: Dict[int, object] = {}
    final = np.arange(num)
    for a in np.argsort(mass, kind="stable"):
        if members[a].shape[0] == 0:
            continue
        feature_gap = np.linalg.norm(centres - centres[a], axis=1) / np.maximum(cloud, 1e-12)
        radius = config.fragment_reach * np.maximum(reach, reach[a])
        boxes_near = np.all((lower - radius[:, None] <= upper[a]) & (lower[a] <= upper + radius[:, None]), axis=1)
        candidates = np.flatnonzero((mass * config.fragment_mass_ratio > mass[a]) & (feature_gap <= 1.0) & boxes_near)
        for b in candidates[np.argsort(feature_gap[candidates], kind="stable")]:
            if b not in trees:
                trees[b] = cKDTree(positions[members[b]])
            gap, _ = trees[b].query(positions[members[a]], k=1, distance_upper_bound=radius[b] * (1 + 1e-12))
            if np.isfinite(gap).any():
                parent[a] = b
                break
    for a in np.argsort(-mass, kind="stable"):  # heaviest first: each parent's own root is already final
        final[a] = final[parent[a]] if parent[a] != a else a
    return final


def _resolve_fragments(labels: np.ndarray, features: np.ndarray, positions: np.ndarray,
                       opacities: Optional[np.ndarray], sample: np.ndarray, semantic: np.ndarray, eps: np.ndarray,
                       config: ClusteringConfig) -> np.ndarray:  # fmt: skip
    """Labels [N] after the fragment merge (on the Gaussians of ``sample``, applied to all) and the scene-relative
    size floor (min_instance_fraction of the median instance's mass). ``semantic`` [N] and ``eps`` [C]: the
    stage-1 clusters and their DBSCAN radii."""
    valid = labels >= 0
    if not valid.any():
        return labels
    num = int(labels.max()) + 1
    weights = opacities[valid] if opacities is not None else None
    mass = np.bincount(labels[valid], weights=weights, minlength=num).astype(np.float64)
    if config.merge_fragments and num > 1:
        inside = sample[labels[sample] >= 0]
        cluster = np.zeros(num, dtype=np.int64)
        cluster[labels[valid]] = semantic[valid]
        reach = np.where(np.isfinite(eps[cluster]), eps[cluster], 0.0)
        parent = fragment_parents(features[inside], positions[inside], labels[inside], mass, reach, config)
        labels = np.where(valid, parent[np.maximum(labels, 0)], NOISE)
        mass = np.bincount(labels[valid], weights=weights, minlength=num).astype(np.float64)
    if config.min_instance_fraction > 0:
        present = np.flatnonzero(np.bincount(labels[valid], minlength=num) > 0)
        floor = config.min_instance_fraction * float(np.median(mass[present]))
        small = np.zeros(num, dtype=bool)
        small[present] = mass[present] < floor
        labels = np.where(valid & small[np.maximum(labels, 0)], NOISE, labels)
    return labels


# ----------------------------------------------------------------------------------------------------------------
# Summaries


def _summaries(labels: np.ndarray, positions: np.ndarray, semantic: np.ndarray):
    """counts [K], centroids [K,3], bbox_min [K,3], bbox_max [K,3], instance_semantic [K] of labels 0..K-1."""
    valid = np.flatnonzero(labels >= 0)
    num_instances = int(labels.max()) + 1 if valid.shape[0] else 0
    if num_instances == 0:
        empty3 = np.zeros((0, 3), np.float32)
        return np.zeros(0, np.int64), empty3, empty3, empty3.copy(), np.zeros(0, np.int64)
    lab = labels[valid]
    order = valid[np.argsort(lab, kind="stable")]
    counts = np.bincount(lab, minlength=num_instances).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sorted_pos = positions[order]
    sums = np.add.reduceat(sorted_pos.astype(np.float64), starts, axis=0)
    centroids = (sums / counts[:, None]).astype(np.float32)
    bbox_min = np.minimum.reduceat(sorted_pos, starts, axis=0).astype(np.float32)
    bbox_max = np.maximum.reduceat(sorted_pos, starts, axis=0).astype(np.float32)
    instance_semantic = semantic[order[starts]].astype(np.int64)
    return counts, centroids, bbox_min, bbox_max, instance_semantic


# ----------------------------------------------------------------------------------------------------------------
# Entry point


def cluster_instances(
    instance_features: ArrayLike,
    positions: ArrayLike,
    opacities: Optional[ArrayLike] = None,
    config: Optional[ClusteringConfig] = None,
) -> InstanceLabels:
    """Per-Gaussian instance labels from the instance features and the Gaussian means (docs/method.md §6).

    Stage 1: HDBSCAN over the features. Stage 2 (``config.spatial_refine``): DBSCAN over the 3D means inside each
    stage-1 cluster; every spatial component is its own instance, DBSCAN noise becomes -1.

    Large scenes (N > ``config.max_points``): both stages run on a subsample (Gaussians with opacity ≥
    ``min_opacity`` when opacities are given, then a seeded uniform random subsample of ``max_points``); every other
    Gaussian takes the stage-1 cluster of its nearest subsample Gaussian in feature space, and the stage-2 instance
    of its nearest subsample Gaussian of that cluster in 3D (noise if none lies within the DBSCAN radius).

    Args:
        instance_features: [N, D_inst] learned instance features f_inst.
        positions: [N, 3] Gaussian means.
        opacities: [N] opacities in [0, 1] (sigmoid of the logits), used only by the reduction; or None.
        config: parameters; defaults to ``ClusteringConfig()``.

    Returns:
        :class:`InstanceLabels` on the device of ``instance_features``. Deterministic: the same input and config
        give the same labels.
    """
    config = config if config is not None else ClusteringConfig()
    on_cuda = isinstance(instance_features, Tensor) and instance_features.is_cuda
    device = instance_features.device if isinstance(instance_features, Tensor) else torch.device("cpu")
    features_np = _to_numpy("instance_features", instance_features, np.float64)
    positions_np = _to_numpy("positions", positions, np.float64)
    opacities_np = None if opacities is None else _to_numpy("opacities", opacities, np.float64).reshape(-1)
    _check_inputs(features_np, positions_np, opacities_np)
    backend = resolve_backend(config.backend, on_cuda)
    num_points = features_np.shape[0]

    timings: Dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    sample = _reduction_indices(num_points, opacities_np, config)
    reduced = sample.shape[0] < num_points
    core = _stage1_indices(sample, opacities_np, config, backend)
    core_semantic = relabel_by_first_index(_run_hdbscan(features_np[core], config, backend))
    lap("hdbscan")

    rest = np.setdiff1d(np.arange(num_points), sample, assume_unique=True) if reduced else None
    if core.shape[0] < num_points:
        semantic = np.empty(num_points, dtype=np.int64)
        semantic[core] = core_semantic
        others = np.setdiff1d(np.arange(num_points), core, assume_unique=True)
        semantic[others] = _assign_features(features_np, instance_features, core, core_semantic, others, config)
        lap("assign_features")
    else:
        semantic = core_semantic
    sample_semantic = semantic[sample]

    eps: Optional[np.ndarray] = None
    if config.spatial_refine:
        use_cuml = on_cuda and _importable("cuml")
        sample_pos = positions_np[sample]
        sample_instances, eps = _spatial_refine(sample_pos, sample_semantic, config, use_cuml)
        lap("dbscan")
        if reduced and eps is not None:
            instances = np.empty(num_points, dtype=np.int64)
            instances[sample] = sample_instances
            instances[rest] = _assign_spatial(
                positions_np[rest], semantic[rest], sample_pos, sample_semantic, sample_instances, eps, config
            )
            lap("assign_spatial")
        elif reduced:
            instances = np.full(num_points, NOISE, dtype=np.int64)
        else:
            instances = sample_instances
        if config.min_instance_size > 0:
            ids, sizes = np.unique(instances[instances >= 0], return_counts=True)
            instances = np.where(np.isin(instances, ids[sizes < config.min_instance_size]), NOISE, instances)
        if (config.merge_fragments or config.min_instance_fraction > 0) and eps is not None:
            instances = relabel_by_first_index(instances)
            instances = _resolve_fragments(instances, features_np, positions_np, opacities_np, sample, semantic, eps,
                                           config)  # fmt: skip
            lap("fragments")
        labels = relabel_by_first_index(instances)

    # Subsample order numbered the stage-1 clusters; renumber over all Gaussians so labels are canonical.
    renumbered = relabel_by_first_index(semantic)
    if eps is not None:
        valid = semantic >= 0
        new_id = np.zeros(eps.shape[0], dtype=np.int64)
        new_id[semantic[valid]] = renumbered[valid]
        eps_renumbered = np.empty_like(eps)
        eps_renumbered[new_id] = eps
        eps = eps_renumbered
    semantic = renumbered
    if not config.spatial_refine:
        labels = semantic.copy()
    counts, centroids, bbox_min, bbox_max, instance_semantic = _summaries(labels, positions_np, semantic)

    def to_t(array: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(array)).to(device)

    return InstanceLabels(
        labels=to_t(labels),
        semantic_labels=to_t(semantic),
        instance_semantic=to_t(instance_semantic),
        counts=to_t(counts),
        centroids=to_t(centroids),
        bbox_min=to_t(bbox_min),
        bbox_max=to_t(bbox_max),
        spatial_eps=None if eps is None else to_t(eps),
        backend=backend,
        num_clustered=int(sample.shape[0]),
        timings=timings,
    )


def restrict_instances(result: InstanceLabels, keep: ArrayLike, positions: ArrayLike) -> InstanceLabels:
    """The clustering of the Gaussians `keep` only (a scene with the others removed): as `cluster_instances` would
    label this partition of them, without clustering again.

    Instance and stage-1 ids are renumbered 0.. by first remaining Gaussian (the canonical numbering), ids left
    without Gaussians are dropped; counts, centroids, boxes and each instance's stage-1 cluster are recomputed over
    the remaining Gaussians (unchanged for an instance that kept all of its Gaussians); the DBSCAN radii follow their
    stage-1 clusters. Settings, backend and `num_clustered` are the source's; `source` is left for the caller.

    Args:
        result: the clustering of all N Gaussians.
        keep: bool [N] the remaining Gaussians.
        positions: [n, 3] means of the remaining Gaussians (the positions the clustering was computed from).
    """
    keep_np = _to_numpy("keep", keep, np.float64).reshape(-1) > 0.5
    positions_np = _to_numpy("positions", positions, np.float64)
    if keep_np.shape[0] != result.labels.shape[0] or positions_np.shape != (int(keep_np.sum()), 3):
        raise ValueError(f"keep must be [N={result.labels.shape[0]}] and positions [n={int(keep_np.sum())}, 3], got "
                         f"{keep_np.shape} and {positions_np.shape}")  # fmt: skip
    device = result.labels.device
    labels = relabel_by_first_index(result.labels.cpu().numpy()[keep_np])
    old_semantic = result.semantic_labels.cpu().numpy()[keep_np]
    semantic = relabel_by_first_index(old_semantic)
    eps = None
    if result.spatial_eps is not None:
        valid = old_semantic >= 0
        old_ids = np.zeros(int(semantic.max()) + 1 if valid.any() else 0, dtype=np.int64)
        old_ids[semantic[valid]] = old_semantic[valid]
        eps = torch.from_numpy(result.spatial_eps.cpu().numpy()[old_ids])
    counts, centroids, bbox_min, bbox_max, instance_semantic = _summaries(labels, positions_np, semantic)

    def to_t(array: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(array)).to(device)

    return InstanceLabels(
        labels=to_t(labels), semantic_labels=to_t(semantic), instance_semantic=to_t(instance_semantic),
        counts=to_t(counts), centroids=to_t(centroids), bbox_min=to_t(bbox_min), bbox_max=to_t(bbox_max),
        spatial_eps=None if eps is None else eps.to(device), backend=result.backend,
        num_clustered=result.num_clustered, parameters=dict(result.parameters), source=result.source,
    )  # fmt: skip
