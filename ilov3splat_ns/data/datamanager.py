"""Full-image data manager that adds each view's semantic supervision to its batch.

Splatfacto's `FullImageDatamanager` with one extra batch entry, `batch["semantics"]`: a `ViewSemantics` of the
batch image, matched by image file-name stem to the scene's semantic cache (SCENE/ilov3splat_cache/, or
LangSplat's SCENE/language_features/). It is built per batch; its targets are sampled by
`ilov3splat_ns.data.targets.sample_view_targets` on the training device from the view read once into a bounded
host-memory cache (`ilov3splat_ns.data.view_tensors`), or, with `targets_on_device` off, from the memory-mapped
files at every step. Views without a cache (when `require_semantics` is off) get no "semantics" entry and train
RGB only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type, Union

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from ilov3splat_ns.data.backdrop import BACKDROP_METADATA_KEY, dataset_backdrop
from ilov3splat_ns.data.scene_check import check_dataparser_scene
from ilov3splat_ns.data.targets import (
    DEFAULT_MASK_WEIGHT,
    SampledTargets,
    nearest_indices,
    pixel_centers_uv,
    sample_view_targets,
)
from ilov3splat_ns.data.view_tensors import ViewTensorCache, ViewTensors, check_mask_ids, same_device
from ilov3splat_ns.formats.cache_layout import DEFAULT_CACHE_DIR_NAME, CacheError, CacheNotFoundError, build_command
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.cache_record import SEMANTICS_METADATA_KEY, SemanticSource, SemanticsRecord, ViewCache
from ilov3splat_ns.formats.langsplat import LANGSPLAT_DIR_NAME, LangSplatCache
from ilov3splat_ns.utils.cli import nerfstudio_boundary


def open_semantic_source(
    scene_dir: Path, cache_dir_name: str = DEFAULT_CACHE_DIR_NAME, langsplat_features: bool = False
) -> SemanticSource:
    """The scene's semantic store: LangSplat features when asked for and present, else our cache."""
    scene_dir = Path(scene_dir)
    if langsplat_features and (scene_dir / LANGSPLAT_DIR_NAME).is_dir():
        return LangSplatCache.open(scene_dir)
    return SemanticCache.open(scene_dir, cache_dir_name)


def sizes_compatible(cache_hw: Tuple[int, int], image_hw: Tuple[int, int]) -> bool:
    """Whether a cache of size cache_hw can describe an image of size image_hw (same aspect, any scale).

    Downscaling rounds each side to an integer (nerfstudio floors, LangSplat truncates), so one pixel of
    slack at either resolution is allowed.
    """
    (hc, wc), (hi, wi) = cache_hw, image_hw
    ratio = wi / wc
    return abs(hc * ratio - hi) <= 1.0 + ratio


class ViewSemantics:
    """Semantic supervision of one batch image, read lazily from the view's cache.

    Args:
        view: the view's cache (memory-mapped).
        image_height: H of the batch image (after any downscale).
        image_width: W of the batch image.
        device: where returned tensors live.
        mask_weight: w of the hybrid CLIP target (see `ilov3splat_ns.data.targets`).
        tensor_cache: where the view's tensors are kept in host memory; given, `sample` runs on `device` from them
            (`ilov3splat_ns.data.view_tensors`), else on the host from lazy reads of the memory-mapped files.
    """

    def __init__(
        self,
        view: ViewCache,
        image_height: int,
        image_width: int,
        device: Union[torch.device, str] = "cpu",
        mask_weight: float = DEFAULT_MASK_WEIGHT,
        tensor_cache: Optional[ViewTensorCache] = None,
    ):
        self.view = view
        self.tensor_cache = tensor_cache
        self.image_height = int(image_height)
        self.image_width = int(image_width)
        self.device = torch.device(device)
        self.mask_weight = float(mask_weight)

    @property
    def stem(self) -> str:
        return self.view.stem

    @property
    def num_masks(self) -> int:
        """K, the number of "whole" masks of the view."""
        return self.view.num_masks

    @cached_property
    def mask_ids(self) -> Tensor:
        """[H, W] int64 local mask id per image pixel, -1 = no mask (nearest cache cell of each pixel centre)."""
        # the nearest-cell rule of sample_view_targets at every pixel centre (`pixel_centers_uv`'s float32 values)
        rows = nearest_indices((torch.arange(self.image_height) + 0.5) / self.image_height, self.view.height)
        cols = nearest_indices((torch.arange(self.image_width) + 0.5) / self.image_width, self.view.width)
        ids = torch.from_numpy(np.asarray(self.view.masks)[rows.numpy()][:, cols.numpy()].astype(np.int64))
        check_mask_ids(self.view, ids)
        return ids.to(self.device)

    @cached_property
    def mask_embeddings(self) -> Tensor:
        """[K, D] float32 unit CLIP embedding of each mask."""
        return torch.from_numpy(np.array(self.view.clip, dtype=np.float32)).to(self.device)

    def pixel_uv(self, rows: Tensor, cols: Tensor) -> Tensor:
        """Normalised coordinates [P, 2] of image pixels (rows [P], cols [P])."""
        return pixel_centers_uv(rows, cols, self.image_height, self.image_width).to(self.device)

    @cached_property
    def tensors(self) -> ViewTensors:
        """The view on `device`, copied asynchronously from the host cache (requires `tensor_cache`)."""
        assert self.tensor_cache is not None
        return self.tensor_cache.get(self.stem, self.view).to(self.device, non_blocking=True)

    def sample(self, pixel_uv: Tensor, scale: Optional[Tensor] = None) -> SampledTargets:
        """Hybrid CLIP target, validity, mask ids and DINO target at pixel_uv [P, 2] and tile scale [P] (or None)."""
        if self.tensor_cache is not None and same_device(pixel_uv.device, self.device):
            return sample_view_targets(self.tensors, pixel_uv, scale, self.mask_weight)
        return sample_view_targets(self.view, pixel_uv, scale, self.mask_weight)

    def __repr__(self) -> str:
        return (
            f"ViewSemantics('{self.stem}', image {self.image_height}x{self.image_width}, cache "
            f"{self.view.height}x{self.view.width}, {self.num_masks} masks)"
        )


@dataclass
class Ilov3SplatDataManagerConfig(FullImageDatamanagerConfig):
    """FullImageDatamanager that also yields each view's semantic supervision as batch["semantics"]."""

    _target: Type = field(default_factory=lambda: Ilov3SplatDataManager)
    cache_dir_name: str = DEFAULT_CACHE_DIR_NAME
    """Folder of the semantic cache inside the scene (built by ilov3splat-preprocess or ilov3splat-oracle-cache)."""
    require_semantics: bool = True
    """Fail when a view has no cache entry; if False such views (or a scene without a cache) train RGB only."""
    langsplat_features: bool = False
    """Read LangSplat's SCENE/language_features/ (its "l" level) instead of our cache when that folder exists."""
    hybrid_mask_weight: float = DEFAULT_MASK_WEIGHT
    """w of the hybrid CLIP target normalize(w·mask + (1−w)·tile); 1 = mask embeddings only."""
    targets_on_device: bool = True
    """Sample each step's semantic targets on the training device, from views read once into (pinned) host memory;
    off: lazy reads of the memory-mapped cache on the host at every step (host work and a GPU sync per step)."""
    host_cache_mb: float = 4096.0
    """Host memory for the views that targets_on_device reads (least recently used dropped beyond it)."""


class Ilov3SplatDataManager(FullImageDatamanager):
    """Adds `batch["semantics"]` (a ViewSemantics) to train and eval batches; see the module docstring."""

    config: Ilov3SplatDataManagerConfig

    def __init__(
        self,
        config: Ilov3SplatDataManagerConfig,
        device: Union[torch.device, str] = "cpu",
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        **kwargs,
    ):
        # Our users' scene mistakes (missing transforms.json or images, sizes, too few frames for the split) are
        # one line each, checked before nerfstudio's dataparser turns them into tracebacks.
        with nerfstudio_boundary():
            self._scene_images = check_dataparser_scene(config.dataparser, config.data)
        super().__init__(
            config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs
        )
        with nerfstudio_boundary():
            self._setup_semantics()

    def _setup_semantics(self) -> None:
        config = self.config
        data = Path(self.dataparser.config.data)
        self.scene_dir = data if data.is_dir() else data.parent
        self.semantic_source: Optional[SemanticSource] = None
        try:
            self.semantic_source = open_semantic_source(
                self.scene_dir, config.cache_dir_name, config.langsplat_features
            )
        except CacheNotFoundError:
            if config.require_semantics:
                raise
            CONSOLE.print(
                f"No semantic cache in {self.scene_dir} (require_semantics=False): training RGB only; "
                f"build one with {build_command(self.scene_dir)}",
                style="bold yellow",
            )
        check_scene = getattr(self.semantic_source, "check_scene", None)
        if check_scene is not None and getattr(self, "_scene_images", None):
            check_scene(self._scene_images)  # a cache copied from another scene (or stale images) is refused
        if self.semantic_source is not None and self.semantic_source.synthetic:
            CONSOLE.print(
                f"Semantic cache {self.semantic_source.location} is SYNTHETIC (producer "
                f"'{self.semantic_source.producer}', built from ground truth, not SAM/CLIP/DINO)",
                style="bold yellow",
            )
        # View key of each image per split, or None where that view trains RGB only.
        self.semantic_keys: Dict[str, List[Optional[str]]] = {
            "train": self._match_views(self.train_dataset, "train"),
            "eval": self._match_views(self.eval_dataset, "eval"),
        }
        # What the producer recorded (widths, text encoder) flows to the model through the dataset metadata, which
        # nerfstudio's pipeline hands to `Model(metadata=...)`.
        self.semantics_record: Optional[SemanticsRecord] = (
            SemanticsRecord.of(self.semantic_source) if self.semantic_source is not None else None
        )
        # The training images' backdrop (alpha or not, border colour) for the model's background colour.
        backdrop = dataset_backdrop(self.train_dataset)
        for dataset in (self.train_dataset, self.eval_dataset):
            dataset.metadata[SEMANTICS_METADATA_KEY] = self.semantics_record
            dataset.metadata[BACKDROP_METADATA_KEY] = backdrop
        self.view_tensor_cache: Optional[ViewTensorCache] = None
        if config.targets_on_device and self.semantic_source is not None:
            on_cuda = torch.device(self.device).type == "cuda"
            self.view_tensor_cache = ViewTensorCache(int(config.host_cache_mb * 2**20), pin_memory=on_cuda)

    def _match_views(self, dataset, split: str) -> List[Optional[str]]:
        """Key each image of a split to its cache view, checking presence, size and headers up front."""
        filenames = dataset._dataparser_outputs.image_filenames
        source = self.semantic_source
        if source is None:
            return [None] * len(filenames)
        keys: List[Optional[str]] = []
        seen: Dict[str, Path] = {}
        skipped: List[str] = []
        for index, filename in enumerate(filenames):
            key = source.key_for_image(filename)
            if key in seen:
                raise CacheError(
                    f"images {seen[key]} and {filename} share the view name '{key}'; semantic caches "
                    f"are keyed by image file-name stem, so rename one"
                )
            seen[key] = Path(filename)
            try:
                self._check_view(source, dataset.cameras[index], key, Path(filename))
            except CacheNotFoundError:
                if self.config.require_semantics:
                    raise
                skipped.append(key)
                keys.append(None)
                continue
            keys.append(key)
        if skipped:
            CONSOLE.print(
                f"{len(skipped)} {split} view(s) have no semantics (e.g. '{skipped[0]}') and train RGB "
                f"only; rebuild with {source.rebuild_command}",
                style="bold yellow",
            )
        return keys

    def _check_view(self, source: SemanticSource, camera: Cameras, key: str, filename: Path) -> None:
        if not source.has_view(key):
            raise CacheNotFoundError(
                f"view '{key}' (image {filename}) has no entry in the semantic cache "
                f"{source.location}; rebuild with {source.rebuild_command}"
            )
        image_hw = (int(camera.height.item()), int(camera.width.item()))
        cache_hw = source.view_size(key)
        if not sizes_compatible(cache_hw, image_hw):
            raise CacheError(
                f"view '{key}': semantic cache is {cache_hw[0]}x{cache_hw[1]} but image {filename} is "
                f"{image_hw[0]}x{image_hw[1]} (different aspect ratio, stale cache); rebuild with "
                f"{source.rebuild_command}"
            )
        if camera.distortion_params is not None and bool(torch.any(camera.distortion_params != 0)):
            # The data manager undistorts the image (and crops it); the cache describes the stored image.
            raise CacheError(
                f"view '{key}': camera has lens distortion, which semantic caches do not support yet; "
                f"undistort the scene first (e.g. COLMAP image_undistorter) and rebuild the cache with "
                f"{source.rebuild_command}"
            )
        source.validate_view(key)

    def semantics_for(self, split: Literal["train", "eval"], image_idx: int, image: Tensor) -> Optional[ViewSemantics]:
        """ViewSemantics of image `image_idx` of a split ([H, W, C] batch image), or None (RGB only)."""
        key = self.semantic_keys[split][image_idx]
        if key is None or self.semantic_source is None:
            return None
        return ViewSemantics(
            self.semantic_source.view(key),
            image.shape[0],
            image.shape[1],
            self.device,
            self.config.hybrid_mask_weight,
            self.view_tensor_cache,
        )

    def _attach(self, split: Literal["train", "eval"], data: Dict) -> Dict:
        semantics = self.semantics_for(split, int(data["image_idx"]), data["image"])
        if semantics is not None:
            data["semantics"] = semantics
        return data

    def next_train(self, step: int) -> Tuple[Cameras, Dict]:
        camera, data = super().next_train(step)
        return camera, self._attach("train", data)

    def next_eval_image(self, step: int) -> Tuple[Cameras, Dict]:
        # next_eval delegates here, so both get semantics.
        camera, data = super().next_eval_image(step)
        return camera, self._attach("eval", data)

    @property
    def fixed_indices_eval_dataloader(self) -> List[Tuple[Cameras, Dict]]:
        return [(camera, self._attach("eval", data)) for camera, data in super().fixed_indices_eval_dataloader]
