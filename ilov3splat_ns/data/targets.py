"""Per-pixel semantic supervision at sampled pixels of one view, read from its (memory-mapped) cache.

Coordinates are normalised image coordinates (u, v) in [0, 1]², u along the width, so the same cache serves
any downscale of the image: pixel (row i, col j) of an H×W render has its centre at ((j+.5)/W, (i+.5)/H) (see
`pixel_centers_uv`). A cache array of size h×w has its cells centred at ((j+.5)/w, (i+.5)/h) too.

Hybrid CLIP target (docs/method.md §1): with m the embedding of the "whole" mask under the pixel and t the pyramid
tile embedding at the requested scale (linear between the two nearest cached scales, bilinear between the four
nearest tile centres, then unit-normalised),

    target = normalize(w·m + (1 − w)·t)   where both exist,
             m or t alone                 where only one exists,
             invalid                      where neither does.

Default w = 0.5: equal parts keep the mask's object identity (sharp, instance-consistent boundaries, what the
instance and selection stages rely on) while the tile supplies the scale-dependent context that lets a query
pick part vs whole; w = 1 is LangSplat's pure mask target, w = 0 LERF's pure pyramid. Without a scale (None)
the tile is the normalised mean over all cached scales, as FMGS averages its pyramid into one map.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ilov3splat_ns.formats.cache_layout import CacheError
from ilov3splat_ns.formats.cache_record import ViewCache

DEFAULT_MASK_WEIGHT = 0.5
_EPS = 1e-6


class SampledTargets(NamedTuple):
    """Supervision at P pixels (unpacks as a 4-tuple)."""

    clip_target: Tensor
    """[P, D] float32 unit hybrid CLIP target (zeros where invalid)."""
    clip_valid: Tensor
    """[P] bool, whether the pixel has a CLIP target."""
    mask_ids: Tensor
    """[P] int64 local "whole"-mask id under the pixel, -1 = no mask."""
    dino_target: Optional[Tensor]
    """[P, Dd] float32 DINO feature (bilinear), or None without a dino stage."""


def pixel_centers_uv(rows: Tensor, cols: Tensor, height: int, width: int) -> Tensor:
    """Normalised coordinates [P, 2] (u, v) of the centres of pixels (rows [P], cols [P]) of an H×W image."""
    u = (cols.to(torch.float32) + 0.5) / width
    v = (rows.to(torch.float32) + 0.5) / height
    return torch.stack([u, v], dim=-1)


def nearest_indices(coords: np.ndarray, size: int) -> np.ndarray:
    """Index of the cell of a size-`size` axis that contains each normalised coordinate (clamped)."""
    return np.clip(np.floor(coords * size), 0, size - 1).astype(np.int64)


def bilinear_corners(coords: np.ndarray, size: int):
    """Two neighbouring cell-centre indices and the weight of the second, for cells centred at (k+.5)/size.

    Borders replicate the outermost cell (clamped), as torch's grid_sample with padding_mode="border".
    """
    grid = np.clip(coords * size - 0.5, 0.0, size - 1.0)
    low = np.floor(grid).astype(np.int64)
    high = np.minimum(low + 1, size - 1)
    return low, high, (grid - low).astype(np.float32)


def bilinear_gather(features: np.ndarray, uv: np.ndarray, device: Union[torch.device, str] = "cpu") -> Tensor:
    """Bilinear interpolation [P, C] float32 of a (memory-mapped) [h, w, C] map at normalised uv [P, 2].

    Only the rows of the four corners of each pixel are read.
    """
    h, w, channels = features.shape
    flat = features.reshape(h * w, channels)
    return _weighted_rows(flat, [(y * w + x, wt) for y, x, wt in _bilinear_terms(uv, h, w)], device)


def _bilinear_terms(uv: np.ndarray, h: int, w: int):
    """The four (row y [P], column x [P], weight [P]) corners of bilinear interpolation on an [h, w] grid."""
    x0, x1, tx = bilinear_corners(uv[:, 0], w)
    y0, y1, ty = bilinear_corners(uv[:, 1], h)
    return [(y0, x0, (1 - ty) * (1 - tx)), (y0, x1, (1 - ty) * tx), (y1, x0, ty * (1 - tx)), (y1, x1, ty * tx)]


def _weighted_rows(flat: np.ndarray, terms, device: Union[torch.device, str]) -> Tensor:
    """sum_c weight_c[p] · flat[index_c[p]] [P, C] on `device`.

    Each distinct row of the (memory-mapped) `flat` is read once; the weighted sum is one fused embedding_bag
    on the device, so no [T, P, C] intermediate is built.
    """
    indices = np.stack([index for index, _ in terms], axis=1)  # [P, T]
    weights = np.stack([np.asarray(weight, dtype=np.float32) for _, weight in terms], axis=1)  # [P, T]
    unique, inverse = np.unique(indices, return_inverse=True)
    rows = torch.from_numpy(np.asarray(flat[unique], dtype=np.float32)).to(device)  # [U, C]
    inverse = torch.from_numpy(inverse.reshape(indices.shape)).to(device)
    return F.embedding_bag(inverse, rows, per_sample_weights=torch.from_numpy(weights).to(device), mode="sum")


def pyramid_tile_embedding(
    pyramid: np.ndarray,
    scales: np.ndarray,
    uv: np.ndarray,
    scale: Optional[np.ndarray],
    device: Union[torch.device, str] = "cpu",
) -> Tensor:
    """Unit tile embeddings [P, D] at uv [P, 2] and tile scale [P] (None: mean over scales); zeros = none.

    Scale is interpolated linearly between the two nearest cached scales (clamped to their range), space
    bilinearly between tile centres.
    """
    num_scales, gh, gw, dim = pyramid.shape
    num_pixels = uv.shape[0]
    flat = pyramid.reshape(num_scales * gh * gw, dim)
    spatial = _bilinear_terms(uv, gh, gw)

    def at_scale(s_index: np.ndarray, s_weight: np.ndarray):
        return [((s_index * gh + y) * gw + x, s_weight * wt) for y, x, wt in spatial]

    if scale is None:
        # Mean over scales of each scale's unit tile embedding.
        out = torch.zeros(num_pixels, dim, device=device)
        ones = np.ones(num_pixels, dtype=np.float32)
        for s in range(num_scales):
            tile = _weighted_rows(flat, at_scale(np.full(num_pixels, s), ones), device)
            out += F.normalize(tile, dim=-1, eps=_EPS)
        return F.normalize(out, dim=-1, eps=_EPS)
    if num_scales == 1:
        s0 = s1 = np.zeros(num_pixels, dtype=np.int64)
        ts = np.zeros(num_pixels, dtype=np.float32)
    else:
        clamped = np.clip(scale, scales[0], scales[-1])
        s0 = np.clip(np.searchsorted(scales, clamped, side="right") - 1, 0, num_scales - 2)
        s1 = s0 + 1
        ts = ((clamped - scales[s0]) / (scales[s1] - scales[s0])).astype(np.float32)
    tile = _weighted_rows(flat, at_scale(s0, 1 - ts) + at_scale(s1, ts), device)
    return F.normalize(tile, dim=-1, eps=_EPS)


def hybrid_clip_target(
    mask_target: Tensor, has_mask: Tensor, tile: Optional[Tensor], has_tile: Tensor, mask_weight: float
) -> "tuple[Tensor, Tensor]":
    """The hybrid CLIP target and its validity at P pixels: normalize(w·m + (1 − w)·t) where both the mask
    embedding m [P, D] and the tile embedding t [P, D] exist, m or t alone where one does (has_mask, has_tile [P])."""
    mask_coef = torch.where(has_mask, torch.where(has_tile, mask_weight, 1.0), 0.0)
    combined = mask_target * mask_coef[:, None]
    if tile is not None:
        tile_coef = torch.where(has_tile, torch.where(has_mask, 1.0 - mask_weight, 1.0), 0.0)
        combined = combined + tile * tile_coef[:, None]
    norm = combined.norm(dim=-1)
    clip_valid = (has_mask | has_tile) & (norm > _EPS)
    return combined * (clip_valid / norm.clamp_min(_EPS))[:, None], clip_valid


def sample_view_targets(
    view: ViewCache,
    pixel_uv: Tensor,
    scale: Optional[Tensor] = None,
    mask_weight: float = DEFAULT_MASK_WEIGHT,
    mask_embeddings: Optional[Tensor] = None,
) -> SampledTargets:
    """Supervision of one view at P pixels.

    Args:
        view: the view's cache.
        pixel_uv: [P, 2] normalised (u, v) in [0, 1] (`pixel_centers_uv` of the rendered pixels).
        scale: [P] tile side as a fraction of the image height, or None (mean over the pyramid's scales).
        mask_weight: w of the hybrid target normalize(w·mask + (1 − w)·tile); 1 = mask only, 0 = tile only.
        mask_embeddings: [K, D] the view's mask embeddings already as a tensor (saves a conversion per call).

    Returns:
        SampledTargets on pixel_uv's device.
    """
    if pixel_uv.ndim != 2 or pixel_uv.shape[1] != 2:
        raise ValueError(f"sample_view_targets: pixel_uv must be [P, 2] normalised (u, v), got {list(pixel_uv.shape)}")
    if scale is not None and scale.shape != pixel_uv.shape[:1]:
        raise ValueError(f"sample_view_targets: scale must be [P] = [{pixel_uv.shape[0]}], got {list(scale.shape)}")
    if not 0.0 <= mask_weight <= 1.0:
        raise ValueError(f"sample_view_targets: mask_weight must lie in [0, 1], got {mask_weight}")
    device = pixel_uv.device
    uv = pixel_uv.detach().to("cpu", torch.float32).numpy()
    num_pixels = uv.shape[0]

    # Mask under each pixel: nearest cell, the same rule as resizing the id map to the render's size.
    rows = nearest_indices(uv[:, 1], view.height)
    cols = nearest_indices(uv[:, 0], view.width)
    mask_ids_np = np.asarray(view.masks[rows, cols]).astype(np.int64)
    if num_pixels and int(mask_ids_np.max()) >= view.num_masks:  # checked before the move: no GPU sync
        raise CacheError(
            f"{view.location}: mask id {int(mask_ids_np.max())} of view '{view.stem}' has no embedding "
            f"({view.num_masks} masks); rebuild with {view.rebuild_command}"
        )
    mask_ids = torch.from_numpy(mask_ids_np).to(device)
    has_mask = mask_ids >= 0

    if mask_embeddings is None:
        mask_embeddings = torch.from_numpy(np.array(view.clip, dtype=np.float32))
    mask_embeddings = mask_embeddings.to(device, torch.float32)
    if view.num_masks > 0:
        mask_target = mask_embeddings[mask_ids.clamp_min(0)]  # [P, D], rows of no-mask pixels weighted 0 below
    else:
        mask_target = torch.zeros(num_pixels, view.clip_dim, device=device)

    tile = None
    has_tile = torch.zeros(num_pixels, dtype=torch.bool, device=device)
    if view.pyramid is not None and view.pyramid_scales is not None:
        scale_np = None if scale is None else scale.detach().to("cpu", torch.float32).numpy()
        tile = pyramid_tile_embedding(view.pyramid, np.asarray(view.pyramid_scales, np.float32), uv, scale_np, device)
        has_tile = tile.norm(dim=-1) > 0.5  # unit where a tile embedding exists, zero where none

    clip_target, clip_valid = hybrid_clip_target(mask_target, has_mask, tile, has_tile, mask_weight)

    dino_target = None
    if view.dino is not None:
        dino_target = bilinear_gather(view.dino, uv, device)
    return SampledTargets(clip_target, clip_valid, mask_ids, dino_target)
