"""A view's semantic cache as torch tensors: the memory-mapped files seen as tensors, or a copy in host memory.

The one target sampler (`ilov3splat_ns.data.targets.sample_view_targets`) reads a view through `ViewTensors`,
which come in two kinds:

- `mapped_view_tensors`: the cache's memory-mapped .npy files seen through `torch.from_numpy`, without a copy;
  the sampler reads only the rows it gathers (memory stays bounded by the pages touched, reads are lazy). The
  path of `targets_on_device` off: host reads at every step.
- `load_view_tensors`: the view read once into (pinned) host memory, kept by a `ViewTensorCache` and uploaded
  whole with a non-blocking copy at each step (lego-400 with 10 pyramid scales: 6.3 MB, ~0.3 ms of copy engine
  time that overlaps the step), so the sampler runs on the training device without host work or GPU syncs. Only
  the copy is added to the GPU memory in use, never a view cache, so the training peak does not grow with the
  number of views.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from typing import NamedTuple, Optional, Union

import numpy as np
import torch
from torch import Tensor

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


def _mapped(array: Optional[np.ndarray]) -> Optional[Tensor]:
    """`array` (an np.memmap, or any ndarray) as a tensor over the same memory: nothing is read or copied."""
    if array is None:
        return None
    array = np.asarray(array)  # an np.memmap stays mapped (asarray returns a view of its buffer)
    if not array.dtype.isnative:
        array = array.astype(array.dtype.newbyteorder("="))  # torch reads native byte order only (copies)
    with warnings.catch_warnings():
        # the cache is mapped read-only; the sampler only gathers from these tensors, never writes
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return torch.from_numpy(array)


def mapped_view_tensors(view: ViewCache) -> ViewTensors:
    """The view's (memory-mapped) arrays as CPU tensors over the same memory, read lazily by what gathers from them.

    Mask ids are not checked here (that would read the whole map): the sampler checks the ids it reads.
    """
    has_pyramid = view.pyramid is not None and view.pyramid_scales is not None
    return ViewTensors(
        masks=_mapped(view.masks),
        clip=_mapped(view.clip),
        pyramid=_mapped(view.pyramid) if has_pyramid else None,
        pyramid_scales=torch.tensor(view.pyramid_scales, dtype=torch.float32) if has_pyramid else None,
        dino=_mapped(view.dino),
    )


def check_mask_ids(view: ViewCache, ids: Tensor) -> None:
    """Raises CacheError naming the view when an id of `ids` (any shape, CPU) lies outside -1..K-1."""
    if ids.numel() == 0:
        return
    high, low = int(ids.max()), int(ids.min())
    if high >= view.num_masks or low < -1:
        bad = high if high >= view.num_masks else low
        raise CacheError(f"{view.location}: mask id {bad} of view '{view.stem}' outside -1..{view.num_masks - 1} "
                         f"(corrupt cache); rebuild with {view.rebuild_command}")  # fmt: skip


def load_view_tensors(view: ViewCache, pin_memory: bool = False) -> ViewTensors:
    """Read a view's files into host tensors (pinned when asked), checking its mask ids once."""
    mapped = mapped_view_tensors(view)
    check_mask_ids(view, mapped.masks)

    def copy(tensor: Optional[Tensor]) -> Optional[Tensor]:
        if tensor is None:
            return None
        out = tensor.clone(memory_format=torch.contiguous_format)
        return out.pin_memory() if pin_memory else out

    return ViewTensors(*(copy(t) for t in mapped))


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
