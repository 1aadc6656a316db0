"""What a consumer of the semantic cache sees: one view's arrays (`ViewCache`), the protocol of a per-view store
(`SemanticSource`: our cache and LangSplat's files) and the record that travels from the data manager to the model
and into every checkpoint (`SemanticsRecord`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Protocol, Tuple, Union, runtime_checkable

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec
from ilov3splat_ns.formats.cache_layout import CacheError

SEMANTICS_METADATA_KEY = "ilov3splat_semantics"
"""Key of the `SemanticsRecord` in nerfstudio's dataset metadata (data manager -> model)."""


@dataclass(frozen=True)
class ViewCache:
    """Semantic data of one view. Arrays are memory-mapped (np.memmap) where the source allows it.

    Pixel convention shared by every array: normalised image coordinates (u, v) in [0, 1]², u along the width,
    with pixel (row i, col j) of an H×W image covering [j/W, (j+1)/W) × [i/H, (i+1)/H).
    """

    stem: str
    """View key: the image file name without extension."""
    height: int
    """H, the height of the mask map (the image size the cache was built at)."""
    width: int
    """W, the width of the mask map."""
    masks: np.ndarray
    """[H, W] int16/int32 "whole"-mask id per pixel, -1 = no mask."""
    clip: np.ndarray
    """[K, D] float16 (float32 for LangSplat files) unit CLIP embedding of each mask; row k <-> mask id k."""
    pyramid: Optional[np.ndarray] = None
    """[S, gh, gw, D] float16 CLIP embeddings of square tiles, tile (i, j) centred at ((j+.5)/gw, (i+.5)/gh);
    all-zero rows mean "no embedding". None when the cache has no pyramid stage."""
    pyramid_scales: Optional[Tuple[float, ...]] = None
    """[S] increasing tile sides as fractions of the image height (LERF's tile_ratio convention)."""
    dino: Optional[np.ndarray] = None
    """[h, w, Dd] float16 low-resolution dense DINO features, cell (i, j) centred at ((j+.5)/w, (i+.5)/h)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """The manifest's entry of this view (height, width, num_masks and producer extras, e.g. instance_ids)."""
    location: str = ""
    """Where the data came from, for error messages."""
    rebuild_command: str = ""
    """The command that rebuilds the cache, for error messages."""

    @property
    def num_masks(self) -> int:
        """K, the number of masks (rows of `clip`)."""
        return int(self.clip.shape[0])

    @property
    def clip_dim(self) -> int:
        """D, the CLIP embedding dimension."""
        return int(self.clip.shape[1])

    @property
    def dino_dim(self) -> Optional[int]:
        """Dd, the DINO feature dimension, or None without a dino stage."""
        return None if self.dino is None else int(self.dino.shape[-1])


@runtime_checkable
class SemanticSource(Protocol):
    """What the data manager needs from a per-view semantic store (`SemanticCache`, `LangSplatCache`)."""

    producer: str
    synthetic: bool

    @property
    def clip_dim(self) -> int: ...

    @property
    def dino_dim(self) -> Optional[int]: ...

    @property
    def text_encoder(self) -> TextEncoderSpec: ...

    @property
    def location(self) -> Path: ...

    @property
    def rebuild_command(self) -> str: ...

    def key_for_image(self, image_filename: Union[str, Path]) -> str: ...

    def has_view(self, stem: str) -> bool: ...

    def view_size(self, stem: str) -> Tuple[int, int]: ...

    def validate_view(self, stem: str) -> None: ...

    def view(self, stem: str) -> ViewCache: ...


@dataclass(frozen=True)
class SemanticsRecord:
    """What a consumer of the semantic cache needs, as its producer recorded it.

    The data manager builds it from the cache it opened and hands it to the model (nerfstudio's dataset
    metadata); the model sizes its heads from it and keeps it in every checkpoint, so queries, evaluation and the
    viewer know the cache and the text encoder a run was trained with.
    """

    producer: str
    """Who wrote the cache: "preprocess", "oracle" or "langsplat"."""
    cache_dir_name: str
    """The cache's folder inside the scene."""
    clip_dim: int
    """D of the language targets."""
    dino_dim: Optional[int]
    """D of the DINO targets, None when the cache has no DINO stage."""
    synthetic: bool
    """Whether the semantics come from ground truth (oracle) rather than foundation models."""
    text_encoder: TextEncoderSpec
    """The text encoder whose embeddings match the language targets."""

    @classmethod
    def of(cls, source: "SemanticSource") -> "SemanticsRecord":
        return cls(source.producer, source.location.name, source.clip_dim, source.dino_dim, source.synthetic,
                   source.text_encoder)  # fmt: skip

    def to_json(self) -> Dict[str, Any]:
        return {"producer": self.producer, "cache_dir_name": self.cache_dir_name, "clip_dim": self.clip_dim,
                "dino_dim": self.dino_dim, "synthetic": self.synthetic,
                "text_encoder": self.text_encoder.to_json()}  # fmt: skip

    @classmethod
    def from_json(cls, data: Any, where: str) -> "SemanticsRecord":
        if not isinstance(data, Mapping):
            raise CacheError(f"{where}: the semantics record must be an object")
        try:
            dino_dim = data["dino_dim"]
            return cls(str(data["producer"]), str(data["cache_dir_name"]), int(data["clip_dim"]),
                       None if dino_dim is None else int(dino_dim), bool(data["synthetic"]),
                       TextEncoderSpec.from_json(data["text_encoder"], where))  # fmt: skip
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, TextEncoderError):
                raise
            raise CacheError(f"{where}: malformed semantics record ({type(err).__name__}: {err})") from None
