"""A view's semantic cache as tensors, sampled on the training device without host work or GPU syncs.

`sample_view_targets` (ilov3splat_ns.data.targets) reads the memory-mapped cache with numpy at every step: it
copies the sampled pixel coordinates to the host (a GPU sync), gathers rows there and uploads the results. Here a
view is read from its files once into (pinned) host memory, uploaded whole with a non-blocking copy at each step
(lego-400 with 10 pyramid scales: 6.3 MB, ~0.3 ms of copy engine time that overlaps the step), and sampled by the
same arithmetic in torch on the device. Only the copy is added to the GPU memory in use, never a view cache, so
the training peak does not grow with the number of views.

`sample_view_tensors` equals `sample_view_targets` (tests/test_view_tensors.py): the same nearest-cell,
bilinear and scale rules in float32, the same weighted sums.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import NamedTuple, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ilov3splat_ns.data.targets import _EPS, DEFAULT_MASK_WEIGHT, SampledTargets, hybrid_clip_target
from ilov3splat_ns.formats.cache_layout import CacheError
from ilov3splat_ns.formats.cache_record import ViewCache


class ViewTensors(NamedTuple):
    """One view's cache arrays as tensors, in the dtypes the cache stores (float16 features, int16/32 ids)."""

    masks: Tensor
    """[h, w] local "whole"-mask id per cache cell, -1 = none."""
    clip: Tensor
    """[K, D] unit CLIP embedding of each mask."""
    pyramid: Optional[Tensor]
    """[S, gh, gw, D] tile embeddings per scale, or None."""
    pyramid_scales: Optional[Tensor]
    """[S] float32 tile scales of the pyramid (ascending), or None."""
    dino: Optional[Tensor]
    """[hd, wd, Dd] DINO features, or None."""

    @property
    def num_masks(self) -> int:
        """K."""
        return int(self.clip.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of all arrays."""
        return sum(t.numel() * t.element_size() for t in self if t is not None)

    def to(self, device: Union[torch.device, str], non_blocking: bool = False) -> "ViewTensors":
        """The same view on `device` (asynchronous from pinned memory with non_blocking)."""
        return ViewTensors(*(None if t is None else t.to(device, non_blocking=non_blocking) for t in self))


def load_view_tensors(view: ViewCache, pin_memory: bool = False) -> ViewTensors:
    """Read a view's files into host tensors (pinned when asked), checking its mask ids once."""

    def tensor(array: Optional[np.ndarray], dtype=None) -> Optional[Tensor]:
        if array is None:
            return None
        out = torch.from_numpy(np.array(array, dtype=dtype))
        return out.pin_memory() if pin_memory else out

    masks = np.asarray(view.masks)
    if masks.size and (int(masks.max()) >= view.num_masks or int(masks.min()) < -1):
        bad = int(masks.max()) if int(masks.max()) >= view.num_masks else int(masks.min())
        raise CacheError(f"{view.location}: mask id {bad} of view '{view.stem}' outside -1..{view.num_masks - 1} "
                         f"(corrupt cache); rebuild with {view.rebuild_command}")  # fmt: skip
    has_pyramid = view.pyramid is not None and view.pyramid_scales is not None
    return ViewTensors(
        masks=tensor(masks),
        clip=tensor(view.clip),
        pyramid=tensor(view.pyramid) if has_pyramid else None,
        pyramid_scales=tensor(view.pyramid_scales, np.float32) if has_pyramid else None,
        dino=tensor(view.dino),
    )


class ViewTensorCache:
    """Views read into host memory, least recently used dropped beyond a byte budget.

    Args:
        max_bytes: budget of host memory; a view larger than it is read again at each use.
        pin_memory: pin the host tensors (for asynchronous uploads to a GPU).
    """

    def __init__(self, max_bytes: int, pin_memory: bool = False):
        self.max_bytes = int(max_bytes)
        self.pin_memory = bool(pin_memory)
        self._views: "OrderedDict[str, ViewTensors]" = OrderedDict()
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._views)

    @property
    def nbytes(self) -> int:
        """Bytes held."""
        return self._bytes

    def get(self, key: str, view: ViewCache) -> ViewTensors:
        """The host tensors of `view` (cached under `key`)."""
        if key in self._views:
            self._views.move_to_end(key)
            return self._views[key]
        tensors = load_view_tensors(view, self.pin_memory)
        if tensors.nbytes <= self.max_bytes:
            while self._views and self._bytes + tensors.nbytes > self.max_bytes:
                _, dropped = self._views.popitem(last=False)
                self._bytes -= dropped.nbytes
            self._views[key] = tensors
            self._bytes += tensors.nbytes
        return tensors


def _nearest(coords: Tensor, size: int) -> Tensor:
    """`targets.nearest_indices` in torch."""
    return torch.floor(coords * size).clamp(0, size - 1).long()


def _corners(coords: Tensor, size: int):
    """`targets.bilinear_corners` in torch: (low, high, weight of high)."""
    grid = (coords * size - 0.5).clamp(0.0, size - 1.0)
    low = torch.floor(grid)
    return low.long(), (low + 1).clamp_max(size - 1).long(), grid - low


def _bilinear_terms(uv: Tensor, h: int, w: int):
    x0, x1, tx = _corners(uv[:, 0], w)
    y0, y1, ty = _corners(uv[:, 1], h)
    return [(y0, x0, (1 - ty) * (1 - tx)), (y0, x1, (1 - ty) * tx), (y1, x0, ty * (1 - tx)), (y1, x1, ty * tx)]


def _weighted_rows(flat: Tensor, terms) -> Tensor:
    """sum_t weight_t[p] · flat[index_t[p]] [P, C] float32, one embedding_bag (no [P, T, C] intermediate)."""
    indices = torch.stack([index for index, _ in terms], dim=1)  # [P, T]
    weights = torch.stack([weight for _, weight in terms], dim=1)  # [P, T]
    return F.embedding_bag(indices, flat.float(), per_sample_weights=weights, mode="sum")


def _pyramid_tiles(pyramid: Tensor, scales: Tensor, uv: Tensor, scale: Optional[Tensor]) -> Tensor:
    """`targets.pyramid_tile_embedding` in torch: unit tile embeddings [P, D], zeros where none."""
    num_scales, gh, gw, dim = pyramid.shape
    num_pixels = uv.shape[0]
    flat = pyramid.reshape(num_scales * gh * gw, dim).float()
    spatial = _bilinear_terms(uv, gh, gw)

    def at_scale(s_index: Tensor, s_weight: Tensor):
        return [((s_index * gh + y) * gw + x, s_weight * wt) for y, x, wt in spatial]

    if scale is None:
        out = torch.zeros(num_pixels, dim, device=uv.device)
        ones = torch.ones(num_pixels, device=uv.device)
        for s in range(num_scales):
            s_index = torch.full((num_pixels,), s, dtype=torch.long, device=uv.device)
            out += F.normalize(_weighted_rows(flat, at_scale(s_index, ones)), dim=-1, eps=_EPS)
        return F.normalize(out, dim=-1, eps=_EPS)
    if num_scales == 1:
        s0 = s1 = torch.zeros(num_pixels, dtype=torch.long, device=uv.device)
        ts = torch.zeros(num_pixels, device=uv.device)
    else:
        clamped = torch.minimum(torch.maximum(scale, scales[0]), scales[-1])
        s0 = (torch.searchsorted(scales, clamped, right=True) - 1).clamp(0, num_scales - 2)
        s1 = s0 + 1
        ts = (clamped - scales[s0]) / (scales[s1] - scales[s0])
    return F.normalize(_weighted_rows(flat, at_scale(s0, 1 - ts) + at_scale(s1, ts)), dim=-1, eps=_EPS)


def sample_view_tensors(
    view: ViewTensors, pixel_uv: Tensor, scale: Optional[Tensor] = None, mask_weight: float = DEFAULT_MASK_WEIGHT
) -> SampledTargets:
    """`sample_view_targets` of a view already on pixel_uv's device: the same targets, computed there.

    Args:
        view: the view's tensors, on the device of pixel_uv.
        pixel_uv: [P, 2] normalised (u, v) in [0, 1].
        scale: [P] tile side as a fraction of the image height, or None (mean over the pyramid's scales).
        mask_weight: w of the hybrid target normalize(w·mask + (1 − w)·tile).
    """
    if pixel_uv.ndim != 2 or pixel_uv.shape[1] != 2:
        raise ValueError(f"sample_view_tensors: pixel_uv must be [P, 2] normalised (u, v), got {list(pixel_uv.shape)}")
    if scale is not None and scale.shape != pixel_uv.shape[:1]:
        raise ValueError(f"sample_view_tensors: scale must be [P] = [{pixel_uv.shape[0]}], got {list(scale.shape)}")
    if not 0.0 <= mask_weight <= 1.0:
        raise ValueError(f"sample_view_tensors: mask_weight must lie in [0, 1], got {mask_weight}")
    uv = pixel_uv.detach().float()
    device = uv.device
    num_pixels = uv.shape[0]
    height, width = view.masks.shape
    mask_ids = view.masks[_nearest(uv[:, 1], height), _nearest(uv[:, 0], width)].long()  # ids checked on loading
    has_mask = mask_ids >= 0
    if view.num_masks > 0:
        mask_target = view.clip.float()[mask_ids.clamp_min(0)]
    else:
        mask_target = torch.zeros(num_pixels, view.clip.shape[1], device=device)

    tile = None
    has_tile = torch.zeros(num_pixels, dtype=torch.bool, device=device)
    if view.pyramid is not None and view.pyramid_scales is not None:
        tile = _pyramid_tiles(view.pyramid, view.pyramid_scales, uv, None if scale is None else scale.detach().float())
        has_tile = tile.norm(dim=-1) > 0.5

    clip_target, clip_valid = hybrid_clip_target(mask_target, has_mask, tile, has_tile, mask_weight)

    dino_target = None
    if view.dino is not None:
        hd, wd, channels = view.dino.shape
        terms = [(y * wd + x, wt) for y, x, wt in _bilinear_terms(uv, hd, wd)]
        dino_target = _weighted_rows(view.dino.reshape(hd * wd, channels), terms)
    return SampledTargets(clip_target, clip_valid, mask_ids, dino_target)


def same_device(a: torch.device, b: torch.device) -> bool:
    """Whether two devices are one: "cuda" (the current CUDA device) matches "cuda:0" when that is current (tensors
    always carry an index, a configured device may not)."""
    if a.type != b.type:
        return False
    if a.type != "cuda":
        return True
    return (a.index if a.index is not None else torch.cuda.current_device()) == (
        b.index if b.index is not None else torch.cuda.current_device()
    )
