"""Small object maps written from known embeddings, shared by the object-map and reliability tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderSpec
from ilov3splat_ns.encoders.oracle import ORACLE_SCHEME
from ilov3splat_ns.object_map import MapObject, ObjectMap
from ilov3splat_ns.object_map.format import MapManifest, write_object_map
from ilov3splat_ns.query.relevancy import CANONICAL_NEGATIVES

CATEGORIES = ("red mug", "blue plate", "green chair", "armchair")
DIM = 64


def map_object(k: int, semantic: int = 0, count: int = 10) -> MapObject:
    centre = np.array([k, 0.0, 0.0])
    return MapObject(id=k, num_gaussians=count, centroid=centre, aabb_min=centre - 0.1, aabb_max=centre + 0.1,
                     obb_center=centre, obb_axes=np.eye(3), obb_half_extents=np.full(3, 0.1), opacity_mass=1.0,
                     visible_opacity_mass=0.01, clip_scale=0.05, embedding_agreement=1.0, semantic_cluster=semantic,
                     labels=[("x", 0.5)], ply="")  # fmt: skip


def write_map(folder: Path, embeddings: np.ndarray, semantic=None, counts=None) -> ObjectMap:
    k = len(embeddings)
    semantic = semantic if semantic is not None else list(range(k))
    counts = counts if counts is not None else [10] * k
    objects = [map_object(i, semantic[i], counts[i]) for i in range(k)]
    spec = TextEncoderSpec.make("oracle", DIM, ORACLE_SCHEME, seed=0, categories=CATEGORIES)
    manifest = MapManifest(text_encoder=spec, num_objects=k, num_gaussians=4,
                           relevancy={"canonical_negatives": list(CANONICAL_NEGATIVES), "temperature": 0.1},
                           selection={"threshold": 0.85, "threshold_mode": "relative", "min_score": 0.55})  # fmt: skip
    write_object_map(folder, manifest, objects, embeddings, np.array([0, -1, 1, 1]))
    return ObjectMap.load(folder)
