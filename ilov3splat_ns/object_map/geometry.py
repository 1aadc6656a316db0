"""Per-object extents from Gaussian centres: centroid, axis-aligned box, oriented box (principal axes)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ObjectBoxes(NamedTuple):
    """Boxes of K objects (rows in the order of the ids given)."""

    centroid: np.ndarray
    """[K, 3] mean centre."""
    aabb_min: np.ndarray
    """[K, 3]."""
    aabb_max: np.ndarray
    """[K, 3]."""
    obb_center: np.ndarray
    """[K, 3] centre of the oriented box (the middle of its extent along each axis, not the centroid)."""
    obb_axes: np.ndarray
    """[K, 3, 3] rows: unit axes, largest spread first, right-handed (det +1)."""
    obb_half_extents: np.ndarray
    """[K, 3] half side lengths along the axes."""


def oriented_box(points: np.ndarray):
    """(center [3], axes [3, 3] rows, half_extents [3]) of the box along the principal axes of points [n, 3].

    The axes are the covariance's eigenvectors (largest variance first; each signed so its largest component is
    positive, the third the cross product of the first two), the extents the points' range along each: the
    PCA box, which for points filling a box is that box to within 1 % (tested on a rotated box).
    """
    points = np.asarray(points, dtype=np.float64)
    centroid = points.mean(axis=0)
    centred = points - centroid
    if len(points) < 2:
        return centroid, np.eye(3), np.zeros(3)
    _, vectors = np.linalg.eigh(centred.T @ centred / len(points))
    axes = vectors[:, ::-1].T.copy()  # rows, descending variance
    for i in range(2):
        if axes[i, np.argmax(np.abs(axes[i]))] < 0:
            axes[i] = -axes[i]
    axes[2] = np.cross(axes[0], axes[1])
    local = centred @ axes.T
    low, high = local.min(axis=0), local.max(axis=0)
    return centroid + ((low + high) / 2) @ axes, axes, (high - low) / 2


def object_boxes(points: np.ndarray, labels: np.ndarray, ids: np.ndarray) -> ObjectBoxes:
    """Boxes of the objects `ids` [K] from points [N, 3] and their object labels [N] (-1 noise ignored)."""
    points = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels)
    order = np.argsort(labels, kind="stable")
    sorted_labels = labels[order]
    starts = np.searchsorted(sorted_labels, ids, side="left")
    ends = np.searchsorted(sorted_labels, ids, side="right")
    rows = []
    for start, end in zip(starts, ends):
        members = points[order[start:end]]
        if len(members) == 0:
            rows.append((np.zeros(3), np.zeros(3), np.zeros(3), (np.zeros(3), np.eye(3), np.zeros(3))))
            continue
        rows.append((members.mean(axis=0), members.min(axis=0), members.max(axis=0), oriented_box(members)))
    k = len(rows)
    return ObjectBoxes(
        centroid=np.array([r[0] for r in rows]).reshape(k, 3),
        aabb_min=np.array([r[1] for r in rows]).reshape(k, 3),
        aabb_max=np.array([r[2] for r in rows]).reshape(k, 3),
        obb_center=np.array([r[3][0] for r in rows]).reshape(k, 3),
        obb_axes=np.array([r[3][1] for r in rows]).reshape(k, 3, 3),
        obb_half_extents=np.array([r[3][2] for r in rows]).reshape(k, 3),
    )
