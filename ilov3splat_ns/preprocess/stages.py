"""The stages of `ilov3splat-preprocess` as one table (`PREPROCESS_STAGES`): per stage, when it runs, what its files
depend on (hashed by the cache writer), the models it needs and how it computes one view's array (docs/method.md §1,
docs/preprocessing.md). A new stage is one more entry here and its name in `formats/cache_layout.py` STAGES.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

from ilov3splat_ns.encoders.clip import clip_weights_name
from ilov3splat_ns.formats.cache_layout import grid_shape
from ilov3splat_ns.formats.cache_writer import CacheWriter
from ilov3splat_ns.preprocess.clip_embeddings import BACKGROUNDS, embed_masks, embed_pyramid
from ilov3splat_ns.preprocess.dino_features import (
    PCA_FILE_NAME,
    CovarianceAccumulator,
    DinoPca,
    dino_grid,
    pca_fit_indices,
)
from ilov3splat_ns.preprocess.models import (
    DINO_PATCH_SIZE,
    PreprocessError,
    dino_weights_name,
    sam_weights_name,
)
from ilov3splat_ns.preprocess.sam_masks import generate_id_map

if TYPE_CHECKING:
    from ilov3splat_ns.preprocess.cli import PreprocessConfig, _Models


class PreprocessWarning(UserWarning):
    """A view was processed but something about it deserves attention (e.g. SAM found no mask)."""


def load_image(path: Path, max_height: int) -> np.ndarray:
    """[H, W, 3] uint8 RGB; taller than max_height: downscaled (Lanczos, aspect kept, width truncated as LangSplat)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("I;16", "I;16B", "I;16L", "I"):
                array = np.asarray(img, dtype=np.float64)
                gray = np.clip(array / (257.0 if array.max() > 255 else 1.0), 0, 255).astype(np.uint8)
                img = Image.fromarray(np.stack([gray] * 3, axis=-1))
            else:
                img = img.convert("RGB")
            height, width = img.height, img.width
            if height > max_height:
                scale = height / max_height
                img = img.resize((max(1, int(width / scale)), max_height), Image.Resampling.LANCZOS)
            return np.array(img, dtype=np.uint8)  # a writable copy (torch.from_numpy warns on read-only)
    except FileNotFoundError:
        raise PreprocessError(f"{path}: image not found (listed by the scene); add it or remove the frame") from None
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise PreprocessError(
            f"{path}: cannot read image ({type(err).__name__}: {err}); fix or replace the file"
        ) from None


# --------------------------------------------------------------------------------------------------------------
# One view


def image_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """[H, W, 3] uint8 -> [3, H, W] float32 in [0, 1] on device."""
    return torch.from_numpy(image).to(device).permute(2, 0, 1).float().div_(255.0)


def dino_features(models: "_Models", image: torch.Tensor, config: PreprocessConfig) -> torch.Tensor:
    """[h, w, C] DINO features of image [3, H, W] in [0, 1]."""
    grid = dino_grid(image.shape[1], image.shape[2], config.dino_short_side, DINO_PATCH_SIZE)
    return models.dino.features(image, grid)


@dataclass
class StageView:
    """One view being processed; the masks stage leaves its id map for the clip stage."""

    stem: str
    path: Path
    image: np.ndarray
    """[H, W, 3] uint8 RGB at the cache's size."""
    image_t: torch.Tensor
    """[3, H, W] float32 in [0, 1] on the run's device."""
    id_map: Optional[np.ndarray] = None
    """[H, W] int mask id per pixel (-1 = none), once known."""


@dataclass
class StageRun:
    """What the stages of one run share."""

    config: PreprocessConfig
    writer: CacheWriter
    shard: Optional[Tuple[int, int]]
    views: List[Tuple[str, Path]]
    device: torch.device
    seconds: Dict[str, float]
    warned: List[str]
    models: Optional["_Models"] = None
    scene_pca: Optional[DinoPca] = None


@dataclass(frozen=True)
class PreprocessStage:
    """A stage of `ilov3splat-preprocess`: when it runs, what its files depend on, the models it needs and how it
    computes one view's array (written by `CacheWriter.write_view` under the stage's name)."""

    name: str
    """The cache stage it writes (formats/cache_layout.py STAGES)."""
    enabled: Callable[[PreprocessConfig], bool]
    """Whether these settings write the stage."""
    settings: Callable[[PreprocessConfig], Dict[str, Any]]
    """What its files depend on (hashed by CacheWriter; device and batch sizes are left out)."""
    models: Tuple[str, ...]
    """Models it needs ("sam", "clip", "dino"), loaded only when it has work left."""
    compute: Callable[[StageRun, StageView], np.ndarray]
    """The stage's array of one view."""
    open: Optional[Callable[[StageRun], None]] = None
    """Run once after the writer kept the current files, before the work left is counted."""
    prepare: Optional[Callable[[StageRun, Any], None]] = None
    """Run once with the models built and the progress display open, before the first view."""


def _common_settings(config: PreprocessConfig) -> Dict[str, Any]:
    return {"max_height": config.max_height, "random_weights": config.random_weights}


def _masks_settings(config: PreprocessConfig) -> Dict[str, Any]:
    return {
        "model": "sam",
        "model_type": config.sam_model_type,
        "weights": sam_weights_name(config.sam_model_type, config.sam_checkpoint, config.random_weights, config.seed),
        "level": "whole (multimask output 2, LangSplat 'l')",
        "painting": "larger masks first; ids by decreasing area",
        **{k: v for k, v in vars(config.mask_settings()).items() if k != "points_per_batch"},
        **_common_settings(config),
    }


def _clip_identity(config: PreprocessConfig) -> Dict[str, Any]:
    return {
        "model": config.clip_model,
        "weights": clip_weights_name(config.clip_model, config.clip_pretrained, config.random_weights, config.seed),
        "background": config.clip_background,
        **_common_settings(config),
    }


def _clip_settings(config: PreprocessConfig) -> Dict[str, Any]:
    return {**_clip_identity(config), "crop": "visible id-map pixels, tight box, square pad, bilinear antialias"}


def _pyramid_settings(config: PreprocessConfig) -> Dict[str, Any]:
    return {
        **_clip_identity(config),
        "scales": list(config.scales()),
        "grid_long_side": config.pyramid_grid_long_side,
        "tile": "square, side scale x image height, centred on grid cells",
    }


def _dino_settings(config: PreprocessConfig) -> Dict[str, Any]:
    return {
        "model": config.dino_model,
        "backend": "hub" if config.dino_hub_dir is not None else "timm",
        "weights": dino_weights_name(config.dino_model, config.dino_weights, config.random_weights, config.seed),
        "short_side": config.dino_short_side,
        "pca": config.dino_pca,
        "pca_views": config.dino_pca_views if config.dino_pca == "scene" else None,
        "normalisation": "unit mean squared norm of the fit features",
        **_common_settings(config),
    }


def _masks(run: StageRun, view: StageView) -> np.ndarray:
    id_map, counts = generate_id_map(run.models.mask_generator, view.image, run.config.mask_settings())
    if counts["painted"] == 0:
        message = (
            f"{view.path}: no SAM mask survived in view '{view.stem}' ({counts['proposals']} proposals); writing "
            f"an all -1 id map with no embeddings (K = 0)"
        )
        warnings.warn(message, PreprocessWarning, stacklevel=2)
        run.warned.append(message)
    view.id_map = id_map
    return id_map


def _clip(run: StageRun, view: StageView) -> np.ndarray:
    if view.id_map is None:
        view.id_map = _kept_masks(run.writer, view.stem, view.image.shape[:2])
    config = run.config
    embeddings = embed_masks(
        run.models.clip,
        view.image_t,
        torch.from_numpy(view.id_map.astype(np.int64)),
        int(view.id_map.max()) + 1,
        config.clip_batch_size,
        BACKGROUNDS[config.clip_background],
    )
    return embeddings.numpy()


def _pyramid(run: StageRun, view: StageView) -> np.ndarray:
    config = run.config
    grid = grid_shape(view.image.shape[0], view.image.shape[1], config.pyramid_grid_long_side)
    tiles = embed_pyramid(
        run.models.clip,
        view.image_t,
        config.scales(),
        grid,
        config.clip_batch_size,
        BACKGROUNDS[config.clip_background],
    )
    return tiles.numpy()


def _dino(run: StageRun, view: StageView) -> np.ndarray:
    features = dino_features(run.models, view.image_t, run.config)
    if run.scene_pca is not None:
        return run.scene_pca.project(features)
    accumulator = CovarianceAccumulator(features.shape[-1])
    accumulator.add(features)
    try:
        return accumulator.fit(run.config.dino_dim).project(features)
    except ValueError as err:
        raise PreprocessError(
            f"{view.path}: --dino-pca view: {err}; use a larger --dino-short-side or --dino-pca scene"
        ) from None


def _open_dino(run: StageRun) -> None:
    """Load the scene PCA the kept dino files were projected with."""
    if run.config.dino_pca != "scene":
        return
    root = run.writer.root
    run.scene_pca = DinoPca.load(root / "dino" / PCA_FILE_NAME, run.writer.stage_hashes["dino"])
    # Files projected with a basis that is gone cannot be mixed with a new fit. Shards fit the same basis from the
    # same views (deterministic), and one shard's files may already be on disk while another starts.
    if run.scene_pca is None and run.shard is None:
        for path in (root / "dino").glob("*.npy"):
            path.unlink()


def _fit_scene_pca(run: StageRun, progress: Any) -> None:
    """Fit the scene PCA (when no current one is on disk) on evenly spaced views, and save it."""
    config = run.config
    if config.dino_pca != "scene" or run.scene_pca is not None:
        return
    start = time.perf_counter()
    indices = pca_fit_indices(len(run.views), config.dino_pca_views)
    task = progress.add_task("dino PCA fit", total=len(indices))
    accumulator = None
    for index in indices:
        image_t = image_tensor(load_image(run.views[index][1], config.max_height), run.device)
        features = dino_features(run.models, image_t, config)
        accumulator = accumulator or CovarianceAccumulator(features.shape[-1])
        accumulator.add(features)
        progress.advance(task)
    try:
        run.scene_pca = accumulator.fit(config.dino_dim)
    except ValueError as err:
        raise PreprocessError(f"--dino-pca scene: {err}; use more views or a larger --dino-short-side") from None
    run.scene_pca.save(
        run.writer.root / "dino" / PCA_FILE_NAME, run.writer.stage_hashes["dino"], [run.views[i][0] for i in indices]
    )
    run.seconds["pca_fit"] = time.perf_counter() - start


PREPROCESS_STAGES: Tuple[PreprocessStage, ...] = (
    PreprocessStage("masks", lambda c: True, _masks_settings, ("sam",), _masks),
    PreprocessStage("clip", lambda c: True, _clip_settings, ("clip",), _clip),
    PreprocessStage("pyramid", lambda c: c.pyramid, _pyramid_settings, ("clip",), _pyramid),
    PreprocessStage(
        "dino", lambda c: c.dino, _dino_settings, ("dino",), _dino, open=_open_dino, prepare=_fit_scene_pca
    ),
)
"""The stages in the order a view goes through them (clip reads the masks stage's id map)."""


def active_stages(config: PreprocessConfig) -> List[PreprocessStage]:
    """The stages these settings write, in order."""
    return [stage for stage in PREPROCESS_STAGES if stage.enabled(config)]


def stage_configs(config: PreprocessConfig) -> Dict[str, Dict[str, Any]]:
    """What each stage's files depend on (hashed by CacheWriter); device and batch sizes are left out."""
    return {stage.name: stage.settings(config) for stage in active_stages(config)}


def _kept_masks(writer: CacheWriter, stem: str, image_hw: Tuple[int, int]) -> np.ndarray:
    """The id map written by an earlier run (its masks stage is current), checked against the image size."""
    path = writer.root / "masks" / f"{stem}.npy"
    id_map = np.load(path, allow_pickle=False).astype(np.int32)
    if id_map.shape != tuple(image_hw):
        raise PreprocessError(
            f"{path}: masks are {id_map.shape[1]}x{id_map.shape[0]} but the image is now "
            f"{image_hw[1]}x{image_hw[0]} (image replaced?); delete {writer.root} and rerun"
        )
    return id_map
