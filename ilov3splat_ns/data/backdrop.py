"""What the training images say about their backdrop, for the model's background colour (`background` auto/learned).

The data manager reads a few training images once and puts a `Backdrop` record into the dataset metadata (nerfstudio
hands it to the model): whether the images carry alpha (RGBA: the alpha says where nothing is, so splatfacto's random
background applies) and the median colour of their border pixels (the first guess at an opaque, open backdrop's
colour, which the learned background then refines).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

BACKDROP_METADATA_KEY = "ilov3splat_backdrop"
"""Key of the `Backdrop` record in nerfstudio's dataset metadata (data manager -> model)."""
MAX_IMAGES = 8
"""Training images read for the estimate (evenly spaced)."""


@dataclass(frozen=True)
class Backdrop:
    """The training images' backdrop as the model needs it."""

    alpha: bool
    """The images carry an alpha channel (RGBA)."""
    border_rgb: Tuple[float, float, float]
    """Per-channel median of the border pixels (top and bottom rows, left and right columns), in [0, 1]."""


def border_pixels(image: np.ndarray) -> np.ndarray:
    """[M, C] the pixels of an image's outermost rows and columns (each pixel once)."""
    h, w = image.shape[:2]
    if h <= 2 or w <= 2:
        return image.reshape(-1, image.shape[-1])
    return np.concatenate([image[0], image[-1], image[1:-1, 0], image[1:-1, -1]])


def estimate_backdrop(images) -> Optional[Backdrop]:
    """The backdrop of uint8 [H, W, 3 or 4] images (None for none). An RGBA image's border colour counts only its
    covered (alpha > 0) pixels."""
    images = list(images)
    if not images:
        return None
    alpha = any(image.shape[-1] == 4 for image in images)
    borders = []
    for image in images:
        pixels = border_pixels(np.asarray(image))
        if pixels.shape[-1] == 4:
            pixels = pixels[pixels[:, 3] > 0, :3]
        borders.append(pixels[:, :3])
    pixels = np.concatenate(borders)
    median = np.median(pixels, axis=0) / 255.0 if len(pixels) else np.full(3, 0.5)
    return Backdrop(alpha=alpha, border_rgb=tuple(float(v) for v in median))


def dataset_backdrop(dataset, max_images: int = MAX_IMAGES) -> Optional[Backdrop]:
    """The backdrop of a nerfstudio dataset's images (a few, evenly spaced); None when they cannot be read."""
    count = len(dataset)
    if count == 0:
        return None
    indices = np.unique(np.linspace(0, count - 1, min(count, max_images)).round().astype(int))
    try:
        # get_image_uint8: RGBA unless the dataparser composites the alpha onto a fixed colour (alpha_color)
        return estimate_backdrop(dataset.get_image_uint8(int(i)).numpy() for i in indices)
    except (OSError, ValueError):
        return None
