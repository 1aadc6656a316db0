"""Low-resolution DINOv2 features of a view, reduced by PCA to the cache's dino_dim (docs/method.md §1, §5).

PCA (`--dino-pca scene`, the default) is fitted once per scene, in a first pass over an evenly spaced subsample of
at most `--dino-pca-views` views: their features are streamed into a float64 mean / covariance accumulator (C × C,
nothing else is held), so every view is projected with the same basis and a feature means the same thing in all
views (the DINO loss compares renders of different views against one field). The fit is stored in
`dino/_pca.npz` with the stage hash, so an interrupted run resumes with the same basis. `--dino-pca view` fits one
PCA per view (no first pass; bases differ between views).

Projection: y = (x − mean) · V · s, V the top-Dd eigenvectors (sign fixed: largest-magnitude entry positive),
s = 1/√(sum of their eigenvalues), so the projected fit features have unit mean squared norm and the DINO loss
weight does not depend on the backbone's feature scale.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np
from torch import Tensor

from ilov3splat_ns.utils.io import atomic_write_bytes

PCA_FILE_NAME = "_pca.npz"
"""Scene PCA inside the dino stage folder (not *.npy, so the cache writer does not count it as a view)."""


def dino_grid(height: int, width: int, short_side: int, patch_size: int) -> Tuple[int, int]:
    """Patch grid (h, w): the image's short side resized to ~`short_side` px, both sides rounded to patches."""
    scale = short_side / min(height, width)
    return max(1, round(height * scale / patch_size)), max(1, round(width * scale / patch_size))


@dataclass
class DinoPca:
    """Mean, basis and scale of the projection (module docstring)."""

    mean: np.ndarray
    """[C] float64."""
    components: np.ndarray
    """[C, Dd] float64, orthonormal columns by decreasing variance."""
    scale: float
    """1/√(sum of the kept eigenvalues)."""
    num_samples: int
    """Feature vectors the fit saw."""

    def project(self, features: Tensor) -> np.ndarray:
        """[..., C] features -> [..., Dd] float32."""
        x = features.double().cpu().numpy()
        return (((x - self.mean) @ self.components) * self.scale).astype(np.float32)

    def save(self, path: Path, stage_hash: str, views: Sequence[str]) -> None:
        buffer = io.BytesIO()
        np.savez(
            buffer,
            mean=self.mean,
            components=self.components,
            scale=np.float64(self.scale),
            num_samples=np.int64(self.num_samples),
            stage_hash=np.str_(stage_hash),
            views=np.asarray(list(views), dtype=np.str_),
        )
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: Path, stage_hash: str) -> Optional["DinoPca"]:
        """The PCA stored at path if it was fitted for `stage_hash`, else None (missing, stale or corrupt)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["stage_hash"]) != stage_hash:
                    return None
                return cls(data["mean"], data["components"], float(data["scale"]), int(data["num_samples"]))
        except (OSError, KeyError, ValueError):
            return None


class CovarianceAccumulator:
    """Streaming float64 mean and covariance of feature vectors (holds C + C² numbers)."""

    def __init__(self, dim: int):
        self.dim = dim
        self.count = 0
        self.total = np.zeros(dim, dtype=np.float64)
        self.outer = np.zeros((dim, dim), dtype=np.float64)

    def add(self, features: Tensor) -> None:
        """Add features [..., C]."""
        x = features.reshape(-1, self.dim).double().cpu().numpy()
        self.count += x.shape[0]
        self.total += x.sum(axis=0)
        self.outer += x.T @ x

    def fit(self, out_dim: int) -> DinoPca:
        """Top-`out_dim` principal directions of everything added."""
        if self.count < 2:
            raise ValueError("PCA needs at least two feature vectors")
        if out_dim > self.dim:
            raise ValueError(f"cannot reduce {self.dim}-d features to {out_dim} dimensions")
        mean = self.total / self.count
        cov = self.outer / self.count - np.outer(mean, mean)
        eigenvalues, eigenvectors = np.linalg.eigh((cov + cov.T) / 2)
        top = np.argsort(eigenvalues)[::-1][:out_dim]
        values = np.clip(eigenvalues[top], 0.0, None)
        vectors = eigenvectors[:, top]
        signs = np.sign(vectors[np.abs(vectors).argmax(axis=0), np.arange(out_dim)])
        vectors = vectors * np.where(signs == 0, 1.0, signs)
        scale = 1.0 / math.sqrt(max(float(values.sum()), 1e-12))
        return DinoPca(mean, vectors, scale, self.count)


def pca_fit_indices(num_views: int, max_views: int) -> list:
    """Evenly spaced view indices (at most max_views) for the scene PCA."""
    if num_views <= max_views:
        return list(range(num_views))
    return sorted({int(round(i)) for i in np.linspace(0, num_views - 1, max_views)})
