"""Per-pixel semantic supervision at sampled pixels of one view: the one target sampler, in torch.

`sample_view_targets` reads a view through `ViewTensors` (`ilov3splat_ns.data.view_tensors`): its memory-mapped
files seen as tensors (only the rows gathered are read), or a copy in host memory uploaded to the training device
(then it runs there without host work or syncs, and inside the compiled semantic losses).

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

import torch
import torch.nn.functional as F
from torch import Tensor

from ilov3splat_ns.data.view_tensors import ViewTensors, check_mask_ids, mapped_view_tensors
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


def nearest_indices(coords: Tensor, size: int) -> Tensor:
    """[P] int64 index of the cell of a size-`size` axis that contains each normalised coordinate (clamped)."""
    return torch.floor(coords * size).clamp(0, size - 1).long()


def bilinear_corners(coords: Tensor, size: int) -> "tuple[Tensor, Tensor, Tensor]":
    """Two neighbouring cell-centre indices [P] and the weight [P] of the second, for cells centred at (k+.5)/size.

    Borders replicate the outermost cell (clamped), as torch's grid_sample with padding_mode="border".
    """
    grid = (coords * size - 0.5).clamp(0.0, size - 1.0)
    low = torch.floor(grid)
    return low.long(), (low + 1).clamp_max(size - 1).long(), grid - low


def _bilinear_terms(uv: Tensor, h: int, w: int):
    """The four (row y [P], column x [P], weight [P]) corners of bilinear interpolation on an [h, w] grid."""
    x0, x1, tx = bilinear_corners(uv[:, 0], w)
    y0, y1, ty = bilinear_corners(uv[:, 1], h)
    return [(y0, x0, (1 - ty) * (1 - tx)), (y0, x1, (1 - ty) * tx), (y1, x0, ty * (1 - tx)), (y1, x1, ty * tx)]


def _weighted_rows(table: Tensor, terms) -> Tensor:
    """sum_t weight_t[p] · table[index_t[p]] [P, C] float32 of a [..., C] table indexed by its flattened leading dims.

    One embedding_bag, so no [P, T, C] intermediate is built. A CPU table (maybe a memory-mapped file) with more
    rows than lookups is read only at the distinct rows gathered, so what is read and converted stays within
    O(P·T·C) whatever the table's size; a smaller one, or any table on a device, is converted whole (on a device
    that needs no host sync, where the row set's size would, and stays traceable by torch.compile). Both give the
    same sums: each bag adds the same rows with the same weights in the same order.
    """
    indices = torch.stack([index for index, _ in terms], dim=1)  # [P, T]
    weights = torch.stack([weight for _, weight in terms], dim=1)  # [P, T]
    rows_in_table = table.shape[:-1].numel()
    if table.device.type == "cpu" and not torch.compiler.is_compiling() and indices.numel() < rows_in_table:
        unique, inverse = torch.unique(indices, return_inverse=True)
        rows = table[torch.unravel_index(unique, table.shape[:-1])].float()  # [U, C], read from the file here
        return F.embedding_bag(inverse, rows, per_sample_weights=weights, mode="sum")
    return F.embedding_bag(indices, table.flatten(0, -2).float(), per_sample_weights=weights, mode="sum")


def pyramid_tile_embedding(pyramid: Tensor, scales: Tensor, uv: Tensor, scale: Optional[Tensor]) -> Tensor:
    """Unit tile embeddings [P, D] at uv [P, 2] and tile scale [P] (None: mean over scales); zeros = none.

    Args:
        pyramid: [S, gh, gw, D] tile embeddings.
        scales: [S] float32 ascending tile scales.
        uv: [P, 2] float32 normalised (u, v).
        scale: [P] float32 tile scale, or None.

    Scale is interpolated linearly between the two nearest cached scales (clamped to their range), space
    bilinearly between tile centres.
    """
    num_scales, gh, gw, dim = pyramid.shape
    num_pixels = uv.shape[0]
    spatial = _bilinear_terms(uv, gh, gw)

    def at_scale(s_index: Tensor, s_weight: Tensor):
        return [((s_index * gh + y) * gw + x, s_weight * wt) for y, x, wt in spatial]

    if scale is None:
        # Mean over scales of each scale's unit tile embedding (FMGS-style average).
        out = torch.zeros(num_pixels, dim, device=uv.device)
        ones = torch.ones(num_pixels, device=uv.device)
        for s in range(num_scales):
            s_index = torch.full((num_pixels,), s, dtype=torch.long, device=uv.device)
            out += F.normalize(_weighted_rows(pyramid, at_scale(s_index, ones)), dim=-1, eps=_EPS)
        return F.normalize(out, dim=-1, eps=_EPS)
    if num_scales == 1:
        s0 = s1 = torch.zeros(num_pixels, dtype=torch.long, device=uv.device)
        ts = torch.zeros(num_pixels, device=uv.device)
    else:
        clamped = torch.minimum(torch.maximum(scale, scales[0]), scales[-1])
        s0 = (torch.searchsorted(scales, clamped, right=True) - 1).clamp(0, num_scales - 2)
        s1 = s0 + 1
        ts = (clamped - scales[s0]) / (scales[s1] - scales[s0])
    return F.normalize(_weighted_rows(pyramid, at_scale(s0, 1 - ts) + at_scale(s1, ts)), dim=-1, eps=_EPS)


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
    view: Union[ViewCache, ViewTensors],
    pixel_uv: Tensor,
    scale: Optional[Tensor] = None,
    mask_weight: float = DEFAULT_MASK_WEIGHT,
) -> SampledTargets:
    """Supervision of one view at P pixels.

    Args:
        view: the view's cache (its memory-mapped files are read lazily, only the rows gathered; mask ids are
            checked as they are read), or its tensors (`ilov3splat_ns.data.view_tensors`; ids checked on loading).
        pixel_uv: [P, 2] normalised (u, v) in [0, 1] (`pixel_centers_uv` of the rendered pixels).
        scale: [P] tile side as a fraction of the image height, or None (mean over the pyramid's scales).
        mask_weight: w of the hybrid target normalize(w·mask + (1 − w)·tile); 1 = mask only, 0 = tile only.

    Returns:
        SampledTargets on pixel_uv's device, computed where the view's tensors are (a view on pixel_uv's device
        needs no host work and no sync).
    """
    if pixel_uv.ndim != 2 or pixel_uv.shape[1] != 2:
        raise ValueError(f"sample_view_targets: pixel_uv must be [P, 2] normalised (u, v), got {list(pixel_uv.shape)}")
    if scale is not None and scale.shape != pixel_uv.shape[:1]:
        raise ValueError(f"sample_view_targets: scale must be [P] = [{pixel_uv.shape[0]}], got {list(scale.shape)}")
    if not 0.0 <= mask_weight <= 1.0:
        raise ValueError(f"sample_view_targets: mask_weight must lie in [0, 1], got {mask_weight}")
    tensors = mapped_view_tensors(view) if isinstance(view, ViewCache) else view
    device = tensors.masks.device
    uv = pixel_uv.detach().to(device, torch.float32)
    num_pixels = uv.shape[0]

    # Mask under each pixel: nearest cell, the same rule as resizing the id map to the render's size.
    height, width = tensors.masks.shape
    mask_ids = tensors.masks[nearest_indices(uv[:, 1], height), nearest_indices(uv[:, 0], width)].long()
    if isinstance(view, ViewCache):
        check_mask_ids(view, mask_ids)  # read from the file just now
    has_mask = mask_ids >= 0
    if tensors.num_masks > 0:
        # [P, D]; rows of no-mask pixels weighted 0 below
        mask_target = tensors.clip[mask_ids.clamp_min(0)].float()
    else:
        mask_target = torch.zeros(num_pixels, tensors.clip.shape[1], device=device)

    tile = None
    has_tile = torch.zeros(num_pixels, dtype=torch.bool, device=device)
    if tensors.pyramid is not None and tensors.pyramid_scales is not None:
        tile_scale = None if scale is None else scale.detach().to(device, torch.float32)
        tile = pyramid_tile_embedding(tensors.pyramid, tensors.pyramid_scales, uv, tile_scale)
        has_tile = tile.norm(dim=-1) > 0.5  # unit where a tile embedding exists, zero where none

    clip_target, clip_valid = hybrid_clip_target(mask_target, has_mask, tile, has_tile, mask_weight)

    dino_target = None
    if tensors.dino is not None:
        hd, wd, _ = tensors.dino.shape
        dino_target = _weighted_rows(tensors.dino, [(y * wd + x, wt) for y, x, wt in _bilinear_terms(uv, hd, wd)])
    targets = SampledTargets(clip_target, clip_valid, mask_ids, dino_target)
    if device == pixel_uv.device:  # both devices of tensors, so both carry their index
        return targets
    return SampledTargets(*(None if t is None else t.to(pixel_uv.device) for t in targets))
