"""The saved result of the two-stage instance clustering: one file per checkpoint, read by every consumer.

Queries, evaluation, export and the viewer all use the same `InstanceLabels` (labels, stage-1 labels, per-instance
centroids and boxes, DBSCAN radii, the settings, and the checkpoint they belong to), so nothing recomputes what
clustering already knows. Stored as an uncompressed .npz of plain arrays plus a JSON header (no pickle):

    step-000599.instances.npz   labels [N] int64, semantic_labels [N], instance_semantic [K], counts [K],
                                centroids [K,3] f32, bbox_min [K,3], bbox_max [K,3], spatial_eps [C] (optional),
                                header: JSON {format, version, key, backend, num_clustered, parameters, source}
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_write_bytes

CLUSTERING_FORMAT = "ilov3splat-instances"
CLUSTERING_VERSION = 2
"""2: the whole clustering result (version 1 stored the labels only)."""
_ARRAYS = ("labels", "semantic_labels", "instance_semantic", "counts", "centroids", "bbox_min", "bbox_max")


class ClusteringFileError(Ilov3SplatError):
    """A saved clustering is unreadable or belongs to something else."""


class CorruptClusteringError(ClusteringFileError):
    """A saved clustering cannot be read (truncated, damaged, another format): it is rebuilt with a notice."""


@dataclass
class InstanceLabels:
    """Result of :func:`cluster_instances`. ``K`` instances, ids 0..K-1 numbered by their first Gaussian."""

    labels: Tensor
    """[N] int64 instance id per Gaussian, -1 = noise (stage-1 noise or stage-2 DBSCAN noise)."""
    semantic_labels: Tensor
    """[N] int64 stage-1 (HDBSCAN) cluster per Gaussian, -1 = noise; equals labels when spatial_refine is off."""
    instance_semantic: Tensor
    """[K] int64 stage-1 cluster each instance came from."""
    counts: Tensor
    """[K] int64 Gaussians per instance."""
    centroids: Tensor
    """[K, 3] float32 mean position per instance."""
    bbox_min: Tensor
    """[K, 3] float32 axis-aligned box, lower corner."""
    bbox_max: Tensor
    """[K, 3] float32 axis-aligned box, upper corner."""
    spatial_eps: Optional[Tensor]
    """[C] float64 DBSCAN radius per stage-1 cluster (inf: too small to split); None if stage 2 was off / idle."""
    backend: str
    """HDBSCAN backend that ran."""
    num_clustered: int
    """Gaussians HDBSCAN saw (N, or the reduction's subsample size)."""
    timings: Dict[str, float] = field(default_factory=dict)
    """Seconds per step (hdbscan, assign_features, dbscan, assign_spatial), for benchmarks."""
    parameters: Dict[str, Any] = field(default_factory=dict)
    """The clustering settings that produced it (ClusteringConfig as a dict)."""
    source: str = ""
    """What was clustered: the checkpoint's fingerprint (file name, size, mtime) when saved beside a run."""

    @property
    def num_instances(self) -> int:
        """K."""
        return int(self.counts.shape[0])

    @property
    def num_semantic(self) -> int:
        """Number of stage-1 clusters."""
        return int(self.semantic_labels.max().item()) + 1 if self.semantic_labels.numel() else 0

    def follow(self, lineage: Tensor, means: Tensor) -> "InstanceLabels":
        """This clustering on Gaussians that densification changed: `lineage` [M] int64 is, for each current
        Gaussian, the index of the Gaussian it descends from among the N clustered ones (split and duplicated
        Gaussians carry their parent's index, pruned ones are absent), `means` [M, 3] their positions. Each Gaussian
        takes its ancestor's labels; the instances keep their ids, their counts, centroids and boxes are those of
        their current Gaussians (an instance left without Gaussians keeps its old centroid and box)."""
        lineage = lineage.to(self.labels.device).long()
        labels, semantic = self.labels[lineage], self.semantic_labels[lineage]
        means = means.detach().to(self.centroids.device, torch.float32)
        kept = labels >= 0
        ids, points = labels[kept], means[kept]
        counts = torch.bincount(ids, minlength=self.num_instances)
        sums = torch.zeros_like(self.centroids).index_add_(0, ids, points)
        present = counts > 0
        centroids = torch.where(present[:, None], sums / counts.clamp_min(1)[:, None].to(sums.dtype), self.centroids)
        index = ids[:, None].expand(-1, 3)
        low = self.bbox_min.scatter_reduce(0, index, points, "amin", include_self=False)
        high = self.bbox_max.scatter_reduce(0, index, points, "amax", include_self=False)
        return replace(self, labels=labels, semantic_labels=semantic, counts=counts.to(self.counts.dtype),
                       centroids=centroids, bbox_min=low, bbox_max=high)  # fmt: skip


def save_clustering(path: Path, result: InstanceLabels, key: str) -> None:
    """Write `result` atomically; `key` identifies what it was computed from (checkpoint + settings)."""
    arrays = {name: getattr(result, name).detach().cpu().numpy() for name in _ARRAYS}
    if result.spatial_eps is not None:
        arrays["spatial_eps"] = result.spatial_eps.detach().cpu().numpy()
    header = {
        "format": CLUSTERING_FORMAT,
        "version": CLUSTERING_VERSION,
        "key": key,
        "backend": result.backend,
        "num_clustered": result.num_clustered,
        "parameters": result.parameters,
        "source": result.source,
    }
    buffer = io.BytesIO()
    np.savez(buffer, header=np.array(json.dumps(header, default=str)), **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_clustering(path: Path, key: Optional[str] = None, num_points: Optional[int] = None) -> InstanceLabels:
    """Read a saved clustering (CPU tensors).

    Raises:
        ClusteringFileError: unreadable, another format or version, another `key`, or not `num_points` labels.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            arrays = {name: np.array(data[name]) for name in _ARRAYS}
            eps = np.array(data["spatial_eps"]) if "spatial_eps" in data.files else None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        # a truncated or damaged file (BadZipFile), an unreadable one, or one without the expected arrays
        raise CorruptClusteringError(f"{path}: unreadable clustering ({type(err).__name__}); it is rebuilt") from None
    if not isinstance(header, dict):
        raise CorruptClusteringError(f"{path}: unreadable clustering (bad header); it is rebuilt")
    if header.get("format") != CLUSTERING_FORMAT or header.get("version") != CLUSTERING_VERSION:
        raise CorruptClusteringError(f"{path}: not a version-{CLUSTERING_VERSION} clustering; it is rebuilt")
    if key is not None and header.get("key") != key:
        raise ClusteringFileError(f"{path}: computed from another checkpoint or settings; it is rebuilt")
    if num_points is not None and arrays["labels"].shape != (num_points,):
        raise CorruptClusteringError(f"{path}: {arrays['labels'].shape[0]} labels for {num_points} Gaussians; rebuilt")
    return InstanceLabels(
        **{name: torch.from_numpy(value) for name, value in arrays.items()},
        spatial_eps=None if eps is None else torch.from_numpy(eps), backend=str(header.get("backend", "")),
        num_clustered=int(header.get("num_clustered", 0)), parameters=dict(header.get("parameters") or {}),
        source=str(header.get("source", "")),
    )  # fmt: skip
