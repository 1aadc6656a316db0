"""CLIP embeddings of a view's mask crops and of its multi-scale tile pyramid (docs/method.md §1).

Mask crop (LangSplat's rule, on the painted id map): the tight box of mask k's *visible* pixels in the id map,
pixels outside the mask set to the background colour, padded to a square with the background (centred), resized
to the model's input (bilinear, antialiased). Using the id map rather than SAM's raw mask makes the clip stage a
function of (image, id map) alone, so it can be recomputed without rerunning SAM, and each embedding describes
exactly the pixels it supervises.

Pyramid tile (LERF's `tile_ratio`): a square of side `scale × image height` centred on each cell centre
((j + .5)/gw, (i + .5)/gh) of the common gh×gw grid; the part outside the image is background (so every tile
keeps its scale). Tiles are cut with `roi_align` (aligned pixel centres, adaptive sampling = box filter when
shrinking), batched.
"""

from __future__ import annotations

from typing import Iterator, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import roi_align

from ilov3splat_ns.encoders.clip import ClipImageEncoder

BACKGROUNDS = {"black": 0.0, "grey": 0.5}
"""Value (RGB in [0, 1]) of suppressed / padded pixels. LangSplat: black."""


def pyramid_scales(num_scales: int, min_scale: float, max_scale: float) -> Tuple[float, ...]:
    """`num_scales` tile sides evenly spaced in [min_scale, max_scale] (fractions of the image height)."""
    if num_scales == 1:
        return (float(min_scale),)
    step = (max_scale - min_scale) / (num_scales - 1)
    return tuple(round(min_scale + i * step, 6) for i in range(num_scales))


def mask_boxes(id_map: Tensor, num_masks: int) -> Tensor:
    """Tight boxes [K, 4] int64 (y0, x0, y1, x1), exclusive ends, of the pixels of each id 0..K−1 in id_map [H, W]."""
    height, width = id_map.shape
    ids = id_map.reshape(-1)
    valid = ids >= 0
    rows = torch.arange(height, device=id_map.device).repeat_interleave(width)[valid]
    cols = torch.arange(width, device=id_map.device).repeat(height)[valid]
    ids = ids[valid].long()
    boxes = torch.empty(num_masks, 4, dtype=torch.int64, device=id_map.device)
    boxes[:, 0] = torch.full((num_masks,), height, device=id_map.device).scatter_reduce(0, ids, rows, "amin")
    boxes[:, 1] = torch.full((num_masks,), width, device=id_map.device).scatter_reduce(0, ids, cols, "amin")
    boxes[:, 2] = torch.full((num_masks,), -1, device=id_map.device).scatter_reduce(0, ids, rows, "amax") + 1
    boxes[:, 3] = torch.full((num_masks,), -1, device=id_map.device).scatter_reduce(0, ids, cols, "amax") + 1
    return boxes


def mask_crops(
    image: Tensor, id_map: Tensor, mask_ids: Sequence[int], boxes: Tensor, size: int, background: float
) -> Tensor:
    """Background-suppressed, square-padded crops [B, 3, size, size] of masks `mask_ids`.

    Args:
        image: [3, H, W] float RGB in [0, 1].
        id_map: [H, W] int mask ids, −1 = none (same device as image).
        mask_ids: which masks.
        boxes: [K, 4] from mask_boxes.
        size: model input side.
        background: value of suppressed and padded pixels.
    """
    crops = []
    for k in mask_ids:
        y0, x0, y1, x1 = (int(v) for v in boxes[k])
        region = image[:, y0:y1, x0:x1]
        inside = (id_map[y0:y1, x0:x1] == k)[None]
        height, width = y1 - y0, x1 - x0
        side = max(height, width)
        canvas = torch.full((3, side, side), background, dtype=image.dtype, device=image.device)
        top, left = (side - height) // 2, (side - width) // 2
        canvas[:, top : top + height, left : left + width] = torch.where(inside, region, background)
        crops.append(
            F.interpolate(canvas[None], size=(size, size), mode="bilinear", align_corners=False, antialias=True)[0]
        )
    if not crops:
        return torch.zeros(0, 3, size, size, device=image.device)
    return torch.stack(crops)


def embed_masks(
    encoder: ClipImageEncoder, image: Tensor, id_map: Tensor, num_masks: int, batch_size: int, background: float
) -> Tensor:
    """Unit CLIP embeddings [K, D] float32 (CPU) of the K masks of id_map (row k <-> id k)."""
    image = image.to(encoder.device)
    id_map = id_map.to(encoder.device)
    boxes = mask_boxes(id_map, num_masks).cpu()
    out = torch.zeros(num_masks, encoder.embed_dim)
    for start in range(0, num_masks, batch_size):
        ids = list(range(start, min(num_masks, start + batch_size)))
        out[start : start + len(ids)] = encoder.encode(
            mask_crops(image, id_map, ids, boxes, encoder.image_size, background)
        )
    return out


def tile_boxes(height: int, width: int, scales: Sequence[float], grid: Tuple[int, int]) -> Tensor:
    """Boxes [S·gh·gw, 4] float (x0, y0, x1, y1) in pixels (pixel j spans [j, j+1)) of the pyramid tiles.

    Order: scale-major, then row, then column, so the result reshapes to [S, gh, gw, 4].
    """
    gh, gw = grid
    cy = (torch.arange(gh, dtype=torch.float64) + 0.5) * height / gh
    cx = (torch.arange(gw, dtype=torch.float64) + 0.5) * width / gw
    cy, cx = torch.meshgrid(cy, cx, indexing="ij")
    boxes = []
    for scale in scales:
        half = 0.5 * scale * height  # LERF: tile side = tile_ratio × image height
        boxes.append(torch.stack([cx - half, cy - half, cx + half, cy + half], dim=-1).reshape(-1, 4))
    return torch.cat(boxes).float()


def iter_tile_crops(image: Tensor, boxes: Tensor, size: int, background: float, batch_size: int) -> Iterator[Tensor]:
    """Batches [B, 3, size, size] of square tiles of image [3, H, W]; outside the image = background."""
    shifted = (image - background)[None]  # roi_align samples 0 outside the image: shift so that 0 = background
    for start in range(0, boxes.shape[0], batch_size):
        chunk = boxes[start : start + batch_size].to(image.device, image.dtype)
        rois = torch.cat([torch.zeros(chunk.shape[0], 1, device=image.device, dtype=image.dtype), chunk], dim=1)
        tiles = roi_align(shifted, rois, output_size=(size, size), spatial_scale=1.0, sampling_ratio=-1, aligned=True)
        yield (tiles + background).clamp_(0.0, 1.0)


def embed_pyramid(
    encoder: ClipImageEncoder,
    image: Tensor,
    scales: Sequence[float],
    grid: Tuple[int, int],
    batch_size: int,
    background: float,
) -> Tensor:
    """Unit CLIP embeddings [S, gh, gw, D] float32 (CPU) of the pyramid tiles of image [3, H, W] in [0, 1]."""
    image = image.to(encoder.device)
    boxes = tile_boxes(image.shape[1], image.shape[2], scales, grid)
    chunks = [
        encoder.encode(tiles) for tiles in iter_tile_crops(image, boxes, encoder.image_size, background, batch_size)
    ]
    return torch.cat(chunks).reshape(len(scales), grid[0], grid[1], encoder.embed_dim)
