"""Reader of LangSplat-style language features, exposed through the same `ViewCache` interface as our cache.

LangSplat's preprocess.py (minghanqin/LangSplat) writes, for each image `<name>.<ext>` of SCENE/images:

    SCENE/language_features/<stem>_s.npy   float32 [4, H, W]  SAM segment ids of levels default, s, m, l
    SCENE/language_features/<stem>_f.npy   float32 [sum_j K_j, 512]  unit CLIP embeddings of all levels' masks

where <stem> is the name up to its first dot. Ids are offset across levels: level j's masks occupy rows
[offset_j, offset_j + K_j) of the features with offset_0 = 0 and offset_j = sum_{i<j} K_i; -1 = no mask. The
maps may be at a lower resolution than the image (LangSplat resizes inputs above 1080p to 1080p), which the
data manager handles like any cache size. Only the "whole" (l) level is used by default, with its ids made
local (0..K_l-1) and its rows of the features as the mask embeddings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderSpec
from ilov3splat_ns.formats.cache_layout import CacheError, CacheNotFoundError
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.formats.npy import NpyHeader, memmap_npy, read_npy_header

LANGSPLAT_DIR_NAME = "language_features"
LANGSPLAT_LEVELS = ("default", "s", "m", "l")
LANGSPLAT_CLIP = ("ViT-B-16", "laion2b_s34b_b88k")
"""The open_clip model and weights LangSplat's preprocessing embeds with (its published settings)."""


class LangSplatCache:
    """LangSplat's per-view `_s.npy` / `_f.npy` pairs, one SAM level at a time (default: "l", the whole masks).

    Args:
        scene_dir: scene folder holding `language_features/`.
        level: which SAM level to expose, one of default / s / m / l.
        dir_name: features folder name inside the scene.
    """

    producer = "langsplat"
    synthetic = False

    def __init__(self, scene_dir: Union[str, Path], level: str = "l", dir_name: str = LANGSPLAT_DIR_NAME):
        self.scene_dir = Path(scene_dir)
        self.root = self.scene_dir / dir_name
        if level not in LANGSPLAT_LEVELS:
            raise CacheError(f"LangSplat level must be one of {', '.join(LANGSPLAT_LEVELS)}, got {level!r}")
        self.level = level
        self.level_index = LANGSPLAT_LEVELS.index(level)
        self._stems = sorted(p.name[: -len("_s.npy")] for p in self.root.glob("*_s.npy"))
        self._clip_dim: Optional[int] = None
        # Level offsets need a pass over the lower levels' maps; computed (and the level's ids checked) once per view.
        self._offsets: Dict[str, Tuple[int, int]] = {}
        # Parsed headers by path: views are validated at setup and opened again every training step.
        self._headers: Dict[Path, NpyHeader] = {}

    @classmethod
    def open(
        cls, scene_dir: Union[str, Path], level: str = "l", dir_name: str = LANGSPLAT_DIR_NAME
    ) -> "LangSplatCache":
        """Open SCENE/language_features/; it must hold at least one `<stem>_s.npy` / `<stem>_f.npy` pair."""
        cache = cls(scene_dir, level, dir_name)
        if not cache.root.is_dir() or not cache._stems:
            raise CacheNotFoundError(
                f"{cache.root}: no LangSplat features (<stem>_s.npy, <stem>_f.npy); build them "
                f"with {cache.rebuild_command}"
            )
        cache._clip_dim = cache._feature_header(cache._stems[0]).shape[1]
        return cache

    # ---- SemanticSource

    @property
    def clip_dim(self) -> int:
        if self._clip_dim is None:
            self._clip_dim = self._feature_header(self._stems[0]).shape[1]
        return self._clip_dim

    @property
    def dino_dim(self) -> Optional[int]:
        return None

    @property
    def text_encoder(self) -> TextEncoderSpec:
        return TextEncoderSpec.make("clip", self.clip_dim, LANGSPLAT_CLIP[0], pretrained=LANGSPLAT_CLIP[1],
                                    random_weights_seed=None)  # fmt: skip

    @property
    def location(self) -> Path:
        return self.root

    @property
    def rebuild_command(self) -> str:
        return (
            f"LangSplat's `python preprocess.py --dataset_path {self.scene_dir}` (or turn langsplat_features off "
            f"and run `ilov3splat-preprocess --data {self.scene_dir}`)"
        )

    @property
    def stems(self) -> List[str]:
        return list(self._stems)

    def key_for_image(self, image_filename: Union[str, Path]) -> str:
        """LangSplat names a view by its image name up to the first dot (`name.split('.')[0]`)."""
        return Path(image_filename).name.split(".")[0]

    def has_view(self, stem: str) -> bool:
        return (self.root / f"{stem}_s.npy").is_file()

    def view_size(self, stem: str) -> Tuple[int, int]:
        header = self._seg_header(stem)
        return header.shape[1], header.shape[2]

    def validate_view(self, stem: str) -> None:
        self._seg_header(stem)
        self._feature_header(stem)

    def view(self, stem: str) -> ViewCache:
        """One view's level as a ViewCache: local mask ids [H, W] int32 (computed) and its feature rows (memmap)."""
        seg_header = self._seg_header(stem)
        feature_header = self._feature_header(stem)
        seg = memmap_npy(self._seg_path(stem), seg_header)
        features = memmap_npy(self._feature_path(stem), feature_header)
        offset, count = self._level_rows(stem, seg, feature_header.shape[0])
        masks = self._level_masks(seg, offset)
        height, width = masks.shape
        return ViewCache(
            stem=stem,
            height=height,
            width=width,
            masks=masks,
            clip=features[offset : offset + count],
            metadata={
                "height": height,
                "width": width,
                "num_masks": count,
                "langsplat_level": self.level,
                "langsplat_row_offset": offset,
            },
            location=str(self._seg_path(stem)),
            rebuild_command=self.rebuild_command,
        )

    # ---- internals

    def _seg_path(self, stem: str) -> Path:
        return self.root / f"{stem}_s.npy"

    def _feature_path(self, stem: str) -> Path:
        return self.root / f"{stem}_f.npy"

    def _header(self, path: Path, stem: str) -> NpyHeader:
        if path in self._headers:
            return self._headers[path]
        try:
            self._headers[path] = read_npy_header(path)
            return self._headers[path]
        except CacheNotFoundError:
            raise CacheNotFoundError(
                f"{path}: missing LangSplat file of view '{stem}'; build it with {self.rebuild_command}"
            ) from None
        except CacheError as err:
            raise CacheError(f"{err}; view '{stem}'; regenerate with {self.rebuild_command}") from None

    def _seg_header(self, stem: str) -> NpyHeader:
        path = self._seg_path(stem)
        header = self._header(path, stem)
        if (
            len(header.shape) != 3
            or header.shape[0] != len(LANGSPLAT_LEVELS)
            or 0 in header.shape
            or header.dtype.kind not in "fiu"
        ):
            raise CacheError(
                f"{path}: LangSplat seg maps must be numeric [4, H, W] (levels default, s, m, l), got "
                f"{header.dtype} {list(header.shape)}; regenerate with {self.rebuild_command}"
            )
        return header

    def _feature_header(self, stem: str) -> NpyHeader:
        path = self._feature_path(stem)
        header = self._header(path, stem)
        if len(header.shape) != 2 or header.dtype.kind != "f" or header.shape[1] == 0:
            raise CacheError(
                f"{path}: LangSplat features must be float [N, D], got {header.dtype} "
                f"{list(header.shape)}; regenerate with {self.rebuild_command}"
            )
        if self._clip_dim is not None and header.shape[1] != self._clip_dim:
            raise CacheError(
                f"{path}: feature dim {header.shape[1]}, other views have {self._clip_dim}; regenerate "
                f"with {self.rebuild_command}"
            )
        return header

    def _level_rows(self, stem: str, seg: np.ndarray, num_rows: int) -> Tuple[int, int]:
        """(offset, count) of the level's rows in the feature file.

        LangSplat offsets level j's ids by the mask counts of the levels before it, and the last mask of a level
        is always visible (it is painted last), so offset_j = max(ids of levels < j) + 1 and the next level's
        offset (or the row count, for the last level) ends it.
        """
        if stem not in self._offsets:

            def level_end(j: int) -> int:
                return 0 if j == 0 else int(np.max(seg[:j])) + 1

            offset = level_end(self.level_index)
            end = num_rows if self.level_index == len(LANGSPLAT_LEVELS) - 1 else level_end(self.level_index + 1)
            if not 0 <= offset <= end <= num_rows:
                raise CacheError(
                    f"{self._seg_path(stem)}: level '{self.level}' spans rows [{offset}, {end}) but "
                    f"{self._feature_path(stem).name} has {num_rows}; regenerate with "
                    f"{self.rebuild_command}"
                )
            masks = self._level_masks(seg, offset)
            if masks.size and (masks.min() < -1 or masks.max() >= end - offset):
                raise CacheError(
                    f"{self._seg_path(stem)}: level '{self.level}' has ids outside its rows "
                    f"[{offset}, {end}) of {self._feature_path(stem).name}; regenerate with "
                    f"{self.rebuild_command}"
                )
            self._offsets[stem] = (offset, end - offset)
        return self._offsets[stem]

    def _level_masks(self, seg: np.ndarray, offset: int) -> np.ndarray:
        """[H, W] int32 local mask ids of the chosen level (-1 = no mask)."""
        level_ids = np.asarray(seg[self.level_index])
        return np.where(level_ids >= 0, level_ids - offset, -1).astype(np.int32)
