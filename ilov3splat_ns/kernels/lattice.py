"""Rendering on a pixel lattice: every s-th pixel of a view, by one small rasterisation.

The semantic losses read the rendered features at a few thousand pixels of the view (`semantic_pixels`), so
rendering every pixel of the view's [H, W, 32] feature map wastes most of the rasteriser's work (its backward
cost grows with pixels × channels; docs/method.md §9). The pixels

    (row, col) = (offset_y + s·i, offset_x + s·j),   i < h_l, j < w_l

form a smaller pinhole image of the same camera: scale the focal lengths by 1/s, move the principal point so
that lattice pixel (i, j)'s centre falls on image pixel (row, col)'s centre, and scale the 2D low-pass `eps2d`
by 1/s² (it is added to the projected covariance in pixel units). Then every projected quantity at a lattice
pixel, mean offset, blurred covariance, alpha, Mip compensation, is the image's, to rounding: the lattice render
equals the full render at those pixels (tests/test_lattice_render.py, reference rasterizer and gsplat).

Two things differ only in which far tails are cut: gsplat keeps a Gaussian in a 16-px tile only within its 3σ
box rounded up to whole pixels, and tiles and pixels are s× larger on the lattice, so the lattice can add
contributions beyond 3σ (alpha < 0.011·opacity) that the full render drops at the same pixel; and the
projection's Jacobian clamp (1.3× the field of view) moves by under one lattice pixel, which only matters for
Gaussians far outside the view. With opacities below 0.35 nothing beyond 3σ reaches alpha 1/255, and the two
renders agree to float rounding.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ilov3splat_ns.errors import InternalError


class LatticeError(InternalError):
    """A pixel lattice that does not fit its image."""


class PixelLattice(NamedTuple):
    """Every `stride`-th pixel of a `height` × `width` image, starting at (offset_y, offset_x)."""

    stride: int
    offset_y: int
    offset_x: int
    height: int
    width: int

    @property
    def lattice_height(self) -> int:
        """h_l, rows of the lattice."""
        return -(-(self.height - self.offset_y) // self.stride)

    @property
    def lattice_width(self) -> int:
        """w_l, columns of the lattice."""
        return -(-(self.width - self.offset_x) // self.stride)

    def image_pixels(self, lattice_rows: Tensor, lattice_cols: Tensor) -> Tuple[Tensor, Tensor]:
        """Image (rows, cols) of lattice pixels (i, j)."""
        return self.offset_y + self.stride * lattice_rows, self.offset_x + self.stride * lattice_cols

    def intrinsics(self, Ks: Tensor) -> Tensor:
        """[C, 3, 3] pinhole intrinsics of the lattice image, from the full image's [C, 3, 3]."""
        s = float(self.stride)
        out = Ks.clone()
        out[:, 0, 0] = Ks[:, 0, 0] / s
        out[:, 1, 1] = Ks[:, 1, 1] / s
        out[:, 0, 1] = Ks[:, 0, 1] / s
        # lattice pixel centre j + 0.5 sits on image pixel centre offset + s·j + 0.5
        out[:, 0, 2] = (Ks[:, 0, 2] - self.offset_x - 0.5) / s + 0.5
        out[:, 1, 2] = (Ks[:, 1, 2] - self.offset_y - 0.5) / s + 0.5
        return out

    def eps2d(self, eps2d: float = 0.3) -> float:
        """The lattice image's 2D low-pass (in its pixel units) for the full image's `eps2d`."""
        return eps2d / float(self.stride) ** 2


LATTICE_TILE_SIZE = 8
"""Tile side of the lattice render. gsplat's cost is per (Gaussian, tile) pair times the tile's pixels, and on the
lattice nearly every Gaussian covers a pixel or two, so it meets about one tile whatever the tile size: 8×8 tiles
(gsplat's smallest with whole warps) cost a quarter of 16×16 ones per pair."""

MIN_LATTICE_PIXELS = 256 * LATTICE_TILE_SIZE**2
"""Fewest pixels of an automatic lattice (256 tiles): with fewer tiles than the GPU has room for thread blocks, each
block walks through thousands of Gaussians alone (measured on an H100: a 77×58 lattice of 16×16 tiles was as slow
as the full 1000×750 render)."""


def auto_stride(height: int, width: int, pixels: int, min_pixels: int = MIN_LATTICE_PIXELS) -> int:
    """The largest stride whose lattice holds at least max(`pixels`, `min_pixels`) pixels at any offset
    (floor(H/s)·floor(W/s)); 1 when even every second pixel would be too few."""
    needed = max(pixels, min_pixels)
    if needed <= 0 or height * width <= needed:
        return 1
    stride = max(int(math.sqrt(height * width / needed)), 1)
    while stride > 1 and (height // stride) * (width // stride) < needed:
        stride -= 1
    return stride


def random_lattice(height: int, width: int, stride: int, generator: Optional[torch.Generator] = None) -> PixelLattice:
    """A lattice of the given stride at a uniformly random offset (drawn on the host: no GPU work or sync)."""
    if stride < 1 or stride > min(height, width):
        raise LatticeError(
            f"lattice stride {stride} does not fit a {height}x{width} image; use 1..{min(height, width)}"
        )
    if stride == 1:
        return PixelLattice(1, 0, 0, height, width)
    offset_y, offset_x = (int(v) for v in torch.randint(stride, (2,), generator=generator))
    return PixelLattice(stride, offset_y, offset_x, height, width)
