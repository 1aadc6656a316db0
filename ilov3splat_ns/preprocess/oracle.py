"""SYNTHETIC oracle semantic cache built from a scene's instance ground truth (no SAM / CLIP / DINO involved).

For scenes with `instances.json` + `instances/<stem>.png` (docs/ground_truth.md): "whole" masks are the
instance ids (background 0 gets no mask), every category gets a fixed pseudo-language embedding (a seeded
Gaussian vector from a stable hash of its name, unit-normalised), pyramid tiles are the normalised mean of the
embeddings of the pixels inside each tile, and DINO features are a random unit vector per instance plus a small
linear position code, averaged over low-resolution cells. `OracleTextEncoder` maps a category name to the same
embedding, so text queries can be answered exactly; the cache is marked `"producer": "oracle"`,
`"synthetic": true`, and says so wherever it is opened. It measures the 3D pipeline, never foundation models.

    ilov3splat-oracle-cache --data SCENE [--clip-dim 512 --dino-dim 16 ...]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ilov3splat_ns.encoders.oracle import (
    ORACLE_SCHEME,
    category_embedding,
    hashed_gaussian,
    normalize_category,
    oracle_text_encoder_spec,
)
from ilov3splat_ns.formats.cache_layout import DEFAULT_CACHE_DIR_NAME, CacheError, grid_shape, transforms_frame_paths
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.cache_writer import open_cache_writer
from ilov3splat_ns.formats.ground_truth import load_ground_truth
from ilov3splat_ns.utils.cli import run_cli

ORACLE_PRODUCER = "oracle"
BACKGROUND_CATEGORY = "background"
"""Category of the visible background's pseudo-instance (the table) in oracle caches."""
SYNTHETIC_NOTE = (
    "SYNTHETIC oracle semantics from ground-truth instances: not SAM/CLIP/DINO outputs; results "
    "measure the 3D pipeline only"
)


@dataclass
class OracleCacheConfig:
    """`ilov3splat-oracle-cache`: write a synthetic semantic cache from a scene's instance ground truth."""

    data: Path
    """Scene folder with transforms.json, instances.json and instances/<image stem>.png."""
    cache_dir_name: str = DEFAULT_CACHE_DIR_NAME
    """Cache folder name inside the scene."""
    clip_dim: int = 512
    """Dimension D of the pseudo-language embeddings (CLIP ViT-B-16: 512)."""
    dino_dim: int = 16
    """Dimension of the pseudo-DINO features (authors' settings: 16 after PCA)."""
    seed: int = 0
    """Seed of every pseudo-random vector (category embeddings, instance features, position code)."""
    pyramid: bool = True
    """Write the multi-scale tile pyramid."""
    pyramid_scales: Tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
    """Tile sides as fractions of the image height (authors' settings: 10 scales in [0.05, 0.5])."""
    pyramid_grid_long_side: int = 32
    """Tile centres along the image's longer side (the other side in proportion)."""
    dino: bool = True
    """Write the pseudo-DINO features."""
    dino_long_side: int = 64
    """Cells of the low-resolution DINO map along the image's longer side."""
    dino_position_weight: float = 0.1
    """Scale of the linear position code added to the per-instance DINO vectors."""
    overwrite: bool = False
    """Replace a cache folder that holds another producer's cache (e.g. ilov3splat-preprocess's SAM/CLIP/DINO
    files), or a finished cache of other settings or images; without it such a cache is kept and nothing runs."""
    background_mask: bool = True
    """Give the visible background (id 0 where depth > 0: the table) a mask and a "background" embedding, as
    SAM and CLIP would; off: background pixels get no mask and no language target."""


def instance_feature(instance_id: int, dim: int = 16, seed: int = 0) -> np.ndarray:
    """Unit pseudo-DINO vector [dim] float32 of an instance id (0 = background gets one too)."""
    vector = hashed_gaussian("instance", str(int(instance_id)), dim, seed)
    return (vector / np.linalg.norm(vector)).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------
# Per-view arrays


def _box_counts(label_map: np.ndarray, labels: Sequence[int], box_sets: Sequence[Tuple]) -> List[np.ndarray]:
    """Pixels of each label inside each box [y0, y1) × [x0, x1), for each (y0, y1, x0, x1) box set:
    [len(labels), *box shape] float64 per set. One integral image per label serves every set (and only one is
    held at a time)."""
    counts: List[List[np.ndarray]] = [[] for _ in box_sets]
    for label in labels:
        integral = np.zeros((label_map.shape[0] + 1, label_map.shape[1] + 1), dtype=np.int64)
        integral[1:, 1:] = np.cumsum(np.cumsum(label_map == label, axis=0), axis=1)
        for per_set, (y0, y1, x0, x1) in zip(counts, box_sets):
            per_set.append(integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0])
    return [
        np.asarray(per_set, dtype=np.float64).reshape(len(labels), *np.broadcast(y0, x0).shape)
        for per_set, (y0, _, x0, _) in zip(counts, box_sets)
    ]


def _tile_bounds(centres: np.ndarray, side: float, size: int) -> Tuple[np.ndarray, np.ndarray]:
    """Pixel range [lo, hi) of tiles of `side` px centred at `centres` px, clipped, at least one pixel."""
    lo = np.clip(np.round(centres - side / 2), 0, size - 1).astype(np.int64)
    hi = np.clip(np.round(centres + side / 2), 0, size).astype(np.int64)
    return lo, np.maximum(hi, lo + 1)


def oracle_view_arrays(
    instance_map: np.ndarray,
    instance_categories: Mapping[int, str],
    config: OracleCacheConfig,
) -> Dict[str, object]:
    """Oracle stage arrays of one view.

    Args:
        instance_map: [H, W] integer instance ids, 0 = background.
        instance_categories: instance id -> category name.
        config: dims, seed, pyramid and dino settings.

    Returns:
        {"masks": [H, W] int (-1 background), "clip": [K, D] float32, "pyramid": [S, gh, gw, D] float32 (if on),
        "dino": [h, w, Dd] float32 (if on), "instance_ids": list of the K instance ids (mask k <-> instance_ids[k])}.
    """
    instance_map = np.asarray(instance_map).astype(np.int64)
    height, width = instance_map.shape
    instance_ids = [int(i) for i in np.unique(instance_map) if i != 0]
    unknown = [i for i in instance_ids if i not in instance_categories]
    if unknown:
        raise CacheError(f"instance ids {unknown[:10]} are not in instances.json")
    # Local mask id = rank of the instance id among those visible in this view.
    lookup = np.full(int(instance_map.max()) + 1, -1, dtype=np.int64)
    lookup[instance_ids] = np.arange(len(instance_ids))
    masks = lookup[instance_map]
    clip = np.zeros((len(instance_ids), config.clip_dim), dtype=np.float32)
    for k, instance_id in enumerate(instance_ids):
        clip[k] = category_embedding(instance_categories[instance_id], config.clip_dim, config.seed)
    out: Dict[str, object] = {"masks": masks, "clip": clip, "instance_ids": instance_ids}

    if config.pyramid:
        gh, gw = grid_shape(height, width, config.pyramid_grid_long_side)
        cx = (np.arange(gw) + 0.5) * width / gw
        cy = (np.arange(gh) + 0.5) * height / gh
        pyramid = np.zeros((len(config.pyramid_scales), gh, gw, config.clip_dim), dtype=np.float32)
        box_sets = []
        for scale in config.pyramid_scales:
            side = scale * height  # LERF: tile side = tile_ratio × image height
            x0, x1 = _tile_bounds(cx, side, width)
            y0, y1 = _tile_bounds(cy, side, height)
            box_sets.append((y0[:, None], y1[:, None], x0[None, :], x1[None, :]))
        for s, counts in enumerate(_box_counts(instance_map, instance_ids, box_sets)):
            summed = np.einsum("kij,kd->ijd", counts, clip.astype(np.float64))  # [gh, gw, D]
            norm = np.linalg.norm(summed, axis=-1, keepdims=True)
            pyramid[s] = np.where(norm > 1e-9, summed / np.maximum(norm, 1e-12), 0.0)
        out["pyramid"] = pyramid

    if config.dino:
        h, w = grid_shape(height, width, config.dino_long_side)
        y_edges = (np.arange(h + 1) * height) // h
        x_edges = (np.arange(w + 1) * width) // w
        all_ids = [0] + instance_ids
        counts = _box_counts(
            instance_map, all_ids, [(y_edges[:-1, None], y_edges[1:, None], x_edges[None, :-1], x_edges[None, 1:])]
        )[0]
        fractions = counts / counts.sum(axis=0, keepdims=True)
        vectors = np.stack([instance_feature(i, config.dino_dim, config.seed) for i in all_ids])  # [K+1, Dd]
        features = np.einsum("kij,kd->ijd", fractions, vectors.astype(np.float64))
        projection = hashed_gaussian("position", "uv", 2 * config.dino_dim, config.seed).reshape(2, config.dino_dim)
        u = (np.arange(w) + 0.5) / w - 0.5
        v = (np.arange(h) + 0.5) / h - 0.5
        uv = np.stack(np.broadcast_arrays(u[None, :], v[:, None]), axis=-1)  # [h, w, 2]
        features += config.dino_position_weight * (uv @ projection) / np.sqrt(2.0)
        out["dino"] = features.astype(np.float32)
    return out


# --------------------------------------------------------------------------------------------------------------
# Whole scene


def _scene_stems(scene_dir: Path, instance_map_paths: Mapping[str, Path]) -> List[str]:
    """The views of the scene: transforms.json's frames if present, else every instance map."""
    frame_paths = transforms_frame_paths(scene_dir)
    if frame_paths is None:
        return sorted(instance_map_paths)
    stems = [path.stem for path in frame_paths]
    duplicated = sorted({stem for stem in stems if stems.count(stem) > 1})
    if duplicated:
        raise CacheError(
            f"{scene_dir / 'transforms.json'}: frames share the file name (stem '{duplicated[0]}'); "
            f"views are keyed by file name without extension, rename one"
        )
    missing = [s for s in stems if s not in instance_map_paths]
    if missing:
        raise CacheError(
            f"{scene_dir / 'instances' / (missing[0] + '.png')}: no instance map for view "
            f"'{missing[0]}' ({len(missing)} of {len(stems)} views lack one); the oracle cache needs "
            f"ground truth for every image"
        )
    return stems


def build_oracle_cache(config: OracleCacheConfig) -> SemanticCache:
    """Write the oracle cache of `config.data` and return it opened for reading."""
    scene_dir = Path(config.data)
    if config.clip_dim < 2 or config.dino_dim < 1:
        raise CacheError(f"--clip-dim must be >= 2 and --dino-dim >= 1, got {config.clip_dim}, {config.dino_dim}")
    if config.pyramid and (config.pyramid_grid_long_side < 1 or not config.pyramid_scales):
        raise CacheError("--pyramid-grid-long-side must be >= 1 and --pyramid-scales non-empty (or --no-pyramid)")
    if config.dino and config.dino_long_side < 1:
        raise CacheError(f"--dino-long-side {config.dino_long_side}: must be >= 1 (or --no-dino)")
    if not math.isfinite(config.dino_position_weight) or config.dino_position_weight < 0:
        raise CacheError(f"--dino-position-weight {config.dino_position_weight}: must be a finite number >= 0")
    gt = load_ground_truth(scene_dir, require_points=False, require_instance_maps=True, check_maps=False)
    stems = _scene_stems(scene_dir, gt.instance_map_paths)
    # Every map is checked (ids, sizes) before the writer touches the cache: a bad map leaves the old cache whole.
    load_ground_truth(scene_dir, require_points=False, require_instance_maps=True, check_maps=True)
    instance_categories = dict(gt.instance_categories)
    background_id = max(instance_categories, default=0) + 1
    if config.background_mask:
        instance_categories[background_id] = BACKGROUND_CATEGORY
    categories = sorted({normalize_category(c) for c in instance_categories.values()})
    background_rule = "own mask where depth > 0" if config.background_mask else "no mask"
    stage_configs: Dict[str, Dict[str, object]] = {
        "masks": {"source": "ground-truth instance maps", "background": background_rule, "mask_order": "instance id"},
        "clip": {"embedding": ORACLE_SCHEME, "seed": config.seed, "categories": categories},
    }
    if config.pyramid:
        stage_configs["pyramid"] = {
            "scales": [float(s) for s in config.pyramid_scales],
            "grid_long_side": config.pyramid_grid_long_side,
            "tile": "normalised mean of the pixels' category embeddings",
        }
    if config.dino:
        stage_configs["dino"] = {
            "long_side": config.dino_long_side,
            "seed": config.seed,
            "position_weight": config.dino_position_weight,
            "feature": "cell mean of per-instance unit vectors + linear position code",
        }
    text_encoder = oracle_text_encoder_spec(categories, config.clip_dim, config.seed)
    frame_paths = transforms_frame_paths(scene_dir)
    scene_images = {p.stem: p for p in frame_paths} if frame_paths is not None else None
    # Before any view is computed: the cache folder must be writable with room for the whole cache.
    writer = open_cache_writer(
        scene_dir,
        ORACLE_PRODUCER,
        stage_configs,
        text_encoder,
        view_sizes=[gt.instance_map(stem).shape for stem in stems[:1]] * len(stems),
        synthetic=True,
        dino_dim=config.dino_dim,
        dino_long_side=config.dino_long_side,
        masks_per_view=len(instance_categories),
        cache_dir_name=config.cache_dir_name,
        extra={
            "note": SYNTHETIC_NOTE,
            "instance_categories": {str(k): v for k, v in sorted(gt.instance_categories.items())},
        },
        overwrite=config.overwrite,
        scene_images=scene_images,
    )
    for stem in stems:
        instance_map = gt.instance_map(stem)
        if config.background_mask:
            visible = gt.depth(stem) > 0 if stem in gt.depth_paths else np.ones(instance_map.shape, dtype=bool)
            instance_map = np.where((instance_map == 0) & visible, background_id, instance_map)
        try:
            arrays = oracle_view_arrays(instance_map, instance_categories, config)
        except CacheError as err:
            raise CacheError(f"{gt.instance_map_paths[stem]}: {err}") from None
        writer.write_view("masks", stem, arrays["masks"], instance_ids=arrays["instance_ids"])
        for stage in ("clip", "pyramid", "dino"):
            if stage in stage_configs:
                writer.write_view(stage, stem, arrays[stage])
    return writer.finalize(expected_stems=stems)


def entrypoint() -> None:
    """Console script `ilov3splat-oracle-cache`."""

    def build(config: OracleCacheConfig) -> None:
        cache = build_oracle_cache(config)
        print(
            f"wrote a SYNTHETIC oracle semantic cache ({len(cache.views)} views, {len(cache.stages)} stages: "
            f"{', '.join(cache.stages)}) to {cache.root}"
        )

    run_cli(build, OracleCacheConfig)


if __name__ == "__main__":
    entrypoint()
