"""`ilov3splat-preprocess`: a scene's semantic cache from SAM, CLIP and DINOv2 (docs/method.md §1).

    ilov3splat-preprocess --data SCENE [--device auto|cuda|cpu] [--sam-model-type vit_h ...]

Per view and stage (docs/cache_layout.md): SAM "whole" masks painted into an id map (`sam_masks.py`), CLIP of
each mask's crop and of a multi-scale tile pyramid (`clip_embeddings.py`), DINOv2 patch features reduced by a
per-scene PCA (`dino_features.py`). Each (view, stage) file is written atomically as soon as it is computed, so
an interrupted run resumes where it stopped; a changed setting invalidates only the stages it enters (per-stage
config hashes of `CacheWriter`). Models are loaded only for stages with work left, and at most one view's
images / masks / features are in memory (the scene PCA holds a C×C covariance).
"""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch

from ilov3splat_ns.encoders.clip import build_clip, clip_text_encoder_spec, clip_weights_name, resolve_clip_weights
from ilov3splat_ns.formats.cache import (
    DEFAULT_CACHE_DIR_NAME,
    CacheError,
    CacheWriter,
    SemanticCache,
    check_stem,
    expected_cache_bytes,
    grid_shape,
    image_fingerprint,
    transforms_frame_paths,
)
from ilov3splat_ns.preprocess.clip_embeddings import (
    BACKGROUNDS,
    embed_masks,
    embed_pyramid,
    pyramid_scales,
)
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
    build_dino,
    build_sam,
    dino_weights_name,
    resolve_device,
    resolve_dino_weights,
    resolve_sam_checkpoint,
    sam_weights_name,
)
from ilov3splat_ns.preprocess.sam_masks import MaskGeneratorSettings, generate_id_map, make_mask_generator
from ilov3splat_ns.utils.cli import check_finite_options, one_line_errors
from ilov3splat_ns.utils.io import check_output_dir

PRODUCER = "preprocess"
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
RANDOM_WEIGHTS_NOTE = (
    "RANDOM WEIGHTS (--random-weights): models randomly initialised, for tests/timing only; "
    "these semantics are meaningless"
)


class PreprocessWarning(UserWarning):
    """A view was processed but something about it deserves attention (e.g. SAM found no mask)."""


@dataclass
class PreprocessConfig:
    """`ilov3splat-preprocess`: build SCENE/ilov3splat_cache/ with SAM, CLIP and DINOv2 (docs/preprocessing.md)."""

    data: Path
    """Scene folder: transforms.json (frames' file_path) or, without it, an images/ folder."""
    cache_dir_name: str = DEFAULT_CACHE_DIR_NAME
    """Cache folder name inside the scene."""
    device: Literal["auto", "cuda", "cpu"] = "auto"
    """Where the models run; auto = cuda when available (CPU works, slowly)."""
    max_height: int = 1080
    """Images taller than this are downscaled to this height (aspect kept) first (LangSplat: 1080)."""
    download: bool = True
    """Download missing official weights into their cache folders ($TORCH_HOME/hub/checkpoints, $HF_HOME)."""
    progress: bool = True
    """Show progress bars with ETA."""
    random_weights: bool = False
    """FOR TESTS/TIMING ONLY: randomly initialised models (seeded by --seed); the cache is labelled and meaningless."""
    seed: int = 0
    """Seed of --random-weights."""
    overwrite: bool = False
    """Replace a cache folder that holds another producer's cache, or a finished cache of other settings or images
    (without it such a cache is kept and the run stops with one line)."""
    shard: Optional[str] = None
    """"i/n": compute only views i, i+n, i+2n, ... (0-based) and leave the manifest to a finalize run; for n
    parallel jobs on one scene (same settings in every job)."""
    finalize_only: bool = False
    """After all --shard jobs: compute nothing, check that every view of every stage is on disk, write the manifest."""
    jobs: int = 1
    """Run this many --shard jobs in parallel on this machine (local executor), then finalize."""

    sam_model_type: str = "vit_h"
    """SAM image encoder: vit_h, vit_l, vit_b or mobile_sam (needs the mobile_sam package)."""
    sam_checkpoint: Optional[str] = None
    """SAM checkpoint path or URL; default: the official file in $TORCH_HOME/hub/checkpoints/."""
    sam_points_per_side: int = 32
    """Prompts per image side of SAM's dense point grid."""
    sam_points_per_batch: int = 64
    """Prompts decoded at once (GPU batch)."""
    sam_pred_iou_thresh: float = 0.7
    """Drop masks whose predicted IoU is at most this."""
    sam_stability_score_thresh: float = 0.85
    """Drop masks whose stability score is below this."""
    sam_box_nms_thresh: float = 0.7
    """Box IoU of SAM's duplicate removal within a crop."""
    sam_crop_n_layers: int = 1
    """Extra layers of image crops SAM reruns on (0 = full image only)."""
    sam_crop_nms_thresh: float = 0.7
    """Box IoU of SAM's duplicate removal across crops."""
    sam_crop_n_points_downscale_factor: int = 1
    """Prompts per side shrink by this factor per crop layer."""
    sam_min_mask_region_area: int = 100
    """Fill holes / remove islands below this many pixels (0 disables)."""
    mask_nms_iou_thresh: float = 0.8
    """Mask NMS: drop a mask with IoU above this with a better-scored one."""
    mask_nms_score_thresh: float = 0.7
    """Mask NMS: drop masks scored (stability × predicted IoU) at most this."""
    mask_nms_inner_thresh: float = 0.5
    """Mask NMS: containment threshold for dropping parts of larger masks."""
    mask_min_visible_pixels: int = 1
    """Masks with fewer visible pixels after painting are dropped."""

    clip_model: str = "ViT-B-16"
    """open_clip model name (its text tower answers queries on the trained run)."""
    clip_pretrained: str = "laion2b_s34b_b88k"
    """open_clip pretrained tag or checkpoint file path."""
    clip_cache_dir: Optional[Path] = None
    """Download/cache folder of open_clip weights; default: the Hugging Face cache ($HF_HOME/hub)."""
    clip_background: Literal["black", "grey"] = "black"
    """Colour of pixels outside the mask and of square padding in crops and tiles."""
    clip_batch_size: int = 128
    """Crops / tiles per CLIP forward pass."""
    clip_half: bool = True
    """fp16 autocast for CLIP on CUDA."""

    pyramid: bool = True
    """Write the multi-scale CLIP tile pyramid."""
    pyramid_num_scales: int = 10
    """Number of tile scales, evenly spaced in [min, max] (on CPU consider 3)."""
    pyramid_min_scale: float = 0.05
    """Smallest tile side as a fraction of the image height."""
    pyramid_max_scale: float = 0.5
    """Largest tile side as a fraction of the image height."""
    pyramid_grid_long_side: int = 32
    """Tile centres along the image's longer side (the other side in proportion)."""

    dino: bool = True
    """Write the DINOv2 features."""
    dino_model: str = "dinov2_vits14"
    """DINOv2 model: dinov2_vits14, dinov2_vitb14 or dinov2_vitl14."""
    dino_weights: Optional[Path] = None
    """DINOv2 checkpoint; default: $TORCH_HOME/hub/checkpoints/<model>_pretrain.pth (the official file)."""
    dino_hub_dir: Optional[Path] = None
    """Local clone of facebookresearch/dinov2: build the model with its torch.hub code instead of timm's ViT."""
    dino_dim: int = 16
    """Dimension of the cached DINO features after PCA."""
    dino_short_side: int = 518
    """DINO input: the image's short side is resized to about this many pixels (patch grid = / 14)."""
    dino_pca: Literal["scene", "view"] = "scene"
    """Fit the PCA once per scene (consistent across views) or per view."""
    dino_pca_views: int = 32
    """Views (evenly spaced) whose features fit the scene PCA."""

    def mask_settings(self) -> MaskGeneratorSettings:
        return MaskGeneratorSettings(
            points_per_side=self.sam_points_per_side,
            points_per_batch=self.sam_points_per_batch,
            pred_iou_thresh=self.sam_pred_iou_thresh,
            stability_score_thresh=self.sam_stability_score_thresh,
            box_nms_thresh=self.sam_box_nms_thresh,
            crop_n_layers=self.sam_crop_n_layers,
            crop_nms_thresh=self.sam_crop_nms_thresh,
            crop_n_points_downscale_factor=self.sam_crop_n_points_downscale_factor,
            min_mask_region_area=self.sam_min_mask_region_area,
            nms_iou_thresh=self.mask_nms_iou_thresh,
            nms_score_thresh=self.mask_nms_score_thresh,
            nms_inner_thresh=self.mask_nms_inner_thresh,
            min_visible_pixels=self.mask_min_visible_pixels,
        )

    def scales(self) -> Tuple[float, ...]:
        return pyramid_scales(self.pyramid_num_scales, self.pyramid_min_scale, self.pyramid_max_scale)


@dataclass
class PreprocessReport:
    """What a run did."""

    cache: Optional[SemanticCache]
    """The finished cache, opened for reading (None after a --shard job: the finalize run writes the manifest)."""
    computed: Dict[str, int]
    """Stage -> views computed in this run."""
    reused: Dict[str, int]
    """Stage -> views kept from an earlier run."""
    seconds: Dict[str, float]
    """Stage -> seconds spent computing it (plus "pca_fit", "models")."""
    models_loaded: List[str] = field(default_factory=list)
    """Models built in this run ("sam", "clip", "dino")."""
    warnings: List[str] = field(default_factory=list)
    """Warning messages (also issued as PreprocessWarning)."""


# --------------------------------------------------------------------------------------------------------------
# Inputs


def shard_of(text: str) -> Tuple[int, int]:
    """(i, n) of "--shard i/n", 0 <= i < n."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise PreprocessError(f"--shard {text!r}: use i/n with integers, e.g. 0/4 ... 3/4") from None
    if not 0 <= index < count:
        raise PreprocessError(f"--shard {text}: need 0 <= i < n")
    return index, count


def _run_shard(config: PreprocessConfig) -> Dict[str, int]:
    return preprocess_scene(config).computed


def run_shards(config: PreprocessConfig, count: int, initializer: Optional[Callable[[], None]] = None) -> None:
    """Run `count` --shard jobs of `config` in parallel processes with the standard library's executor
    (concurrent.futures, spawned processes). On a cluster, submit the same `--shard i/n` commands as an array job and
    finalize with `--finalize-only` (docs/preprocessing.md).

    Args:
        initializer: run first in every shard process (e.g. to register extra architectures).
    """
    import dataclasses
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    shards = [dataclasses.replace(config, shard=f"{i}/{count}", jobs=1, progress=False) for i in range(count)]
    context = multiprocessing.get_context("spawn")  # no fork of a process that may hold CUDA or OpenMP state
    with ProcessPoolExecutor(max_workers=count, mp_context=context, initializer=initializer) as pool:
        futures = [pool.submit(_run_shard, shard) for shard in shards]
        for shard, future in zip(shards, futures):
            error = future.exception()
            if error is not None:
                raise PreprocessError(f"--jobs {count}: shard {shard.shard} failed ({error}); finished views are "
                                      f"kept, rerun the same command to resume") from None  # fmt: skip


def validate_config(config: PreprocessConfig) -> None:
    """Range checks; raise PreprocessError naming the flag."""

    def need(condition: bool, flag: str, rule: str) -> None:
        if not condition:
            raise PreprocessError(f"{flag} {getattr(config, flag[2:].replace('-', '_'))!r}: {rule}")

    check_finite_options(config)
    # IoU thresholds of the duplicate removals (score filters may lie outside [0, 1]: they then keep all or none)
    for flag in ("--sam-box-nms-thresh", "--sam-crop-nms-thresh", "--mask-nms-iou-thresh", "--mask-nms-inner-thresh"):
        need(0.0 <= getattr(config, flag[2:].replace("-", "_")) <= 1.0, flag, "must be in [0, 1]")
    need(config.sam_min_mask_region_area >= 0, "--sam-min-mask-region-area", "must be >= 0")
    need(config.mask_min_visible_pixels >= 0, "--mask-min-visible-pixels", "must be >= 0")

    need(config.max_height >= 8, "--max-height", "must be at least 8")
    need(config.jobs >= 1, "--jobs", "must be at least 1")
    if config.shard is not None:
        shard_of(config.shard)
        need(config.jobs == 1, "--jobs", "runs the shards itself; drop --shard")
        need(not config.finalize_only, "--finalize-only", "finalizes after the shards; drop --shard")
    need(config.sam_points_per_side >= 1, "--sam-points-per-side", "must be at least 1")
    need(config.sam_points_per_batch >= 1, "--sam-points-per-batch", "must be at least 1")
    need(config.sam_crop_n_layers >= 0, "--sam-crop-n-layers", "must be >= 0")
    need(config.sam_crop_n_points_downscale_factor >= 1, "--sam-crop-n-points-downscale-factor", "must be >= 1")
    need(config.clip_batch_size >= 1, "--clip-batch-size", "must be at least 1")
    if config.pyramid:
        need(config.pyramid_num_scales >= 1, "--pyramid-num-scales", "must be at least 1")
        need(0 < config.pyramid_min_scale <= 1, "--pyramid-min-scale", "must be in (0, 1]")
        need(0 < config.pyramid_max_scale <= 1, "--pyramid-max-scale", "must be in (0, 1]")
        need(
            config.pyramid_num_scales == 1 or config.pyramid_min_scale < config.pyramid_max_scale,
            "--pyramid-max-scale",
            "must exceed --pyramid-min-scale when there are several scales",
        )
        need(config.pyramid_grid_long_side >= 1, "--pyramid-grid-long-side", "must be at least 1")
    if config.dino:
        need(config.dino_dim >= 1, "--dino-dim", "must be at least 1")
        need(config.dino_short_side >= DINO_PATCH_SIZE, "--dino-short-side", f"must be at least {DINO_PATCH_SIZE}")
        need(config.dino_pca_views >= 1, "--dino-pca-views", "must be at least 1")


def scene_views(scene_dir: Path) -> List[Tuple[str, Path]]:
    """(stem, image path) of every view: transforms.json's frames in order, else images/* sorted by name."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise PreprocessError(
            f"--data {scene_dir}: no such folder; pass a scene folder with transforms.json or images/"
        )
    try:
        frame_paths = transforms_frame_paths(scene_dir)
    except CacheError as err:
        raise PreprocessError(str(err)) from None
    if frame_paths is not None:
        paths = [_with_extension(p) for p in frame_paths]
        where = str(scene_dir / "transforms.json")
    elif (scene_dir / "images").is_dir():
        paths = sorted(p for p in (scene_dir / "images").iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        where = str(scene_dir / "images")
    else:
        raise PreprocessError(f"--data {scene_dir}: neither transforms.json nor an images/ folder found")
    if not paths:
        raise PreprocessError(f"{where}: no images")
    views, seen = [], {}
    for path in paths:
        stem = path.stem
        if stem in seen:
            raise PreprocessError(
                f"{path}: same name (stem '{stem}') as {seen[stem]}; the cache keys views by file "
                f"name without extension, rename one"
            )
        try:
            check_stem(stem)
        except CacheError as err:
            raise PreprocessError(f"{path}: {err}") from None
        seen[stem] = path
        views.append((stem, path))
    return views


def _with_extension(path: Path) -> Path:
    """nerfstudio accepts a file_path without extension; find the image it means."""
    if path.suffix or path.is_file():
        return path
    for ext in IMAGE_EXTENSIONS:
        if path.with_suffix(ext).is_file():
            return path.with_suffix(ext)
    return path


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


def stage_configs(config: PreprocessConfig) -> Dict[str, Dict[str, Any]]:
    """What each stage's files depend on (hashed by CacheWriter); device and batch sizes are left out."""
    seed = config.seed
    common = {"max_height": config.max_height, "random_weights": config.random_weights}
    masks = {
        "model": "sam",
        "model_type": config.sam_model_type,
        "weights": sam_weights_name(config.sam_model_type, config.sam_checkpoint, config.random_weights, seed),
        "level": "whole (multimask output 2, LangSplat 'l')",
        "painting": "larger masks first; ids by decreasing area",
        **{k: v for k, v in vars(config.mask_settings()).items() if k != "points_per_batch"},
        **common,
    }
    clip_identity = {
        "model": config.clip_model,
        "weights": clip_weights_name(config.clip_model, config.clip_pretrained, config.random_weights, seed),
        "background": config.clip_background,
        **common,
    }
    configs: Dict[str, Dict[str, Any]] = {
        "masks": masks,
        "clip": {**clip_identity, "crop": "visible id-map pixels, tight box, square pad, bilinear antialias"},
    }
    if config.pyramid:
        configs["pyramid"] = {
            **clip_identity,
            "scales": list(config.scales()),
            "grid_long_side": config.pyramid_grid_long_side,
            "tile": "square, side scale x image height, centred on grid cells",
        }
    if config.dino:
        configs["dino"] = {
            "model": config.dino_model,
            "backend": "hub" if config.dino_hub_dir is not None else "timm",
            "weights": dino_weights_name(config.dino_model, config.dino_weights, config.random_weights, seed),
            "short_side": config.dino_short_side,
            "pca": config.dino_pca,
            "pca_views": config.dino_pca_views if config.dino_pca == "scene" else None,
            "normalisation": "unit mean squared norm of the fit features",
            **common,
        }
    return configs


# --------------------------------------------------------------------------------------------------------------
# Models, loaded only for stages with work left


class _Models:
    """Resolves weights and builds the models of the stages with work left, before any view is processed (fail
    fast: a missing or corrupt checkpoint stops the run before hours of SAM, not after)."""

    def __init__(
        self, config: PreprocessConfig, device: torch.device, stages: Sequence[str], seconds: Dict[str, float]
    ):
        self.config = config
        self.device = device
        self.loaded: List[str] = []
        self._seconds = seconds
        self._sam = self._clip = self._dino = None
        self._paths: Dict[str, Optional[Path]] = {}
        if config.random_weights:
            return
        # all weights are resolved before any model is built: every missing file is reported before heavy work
        if "masks" in stages:
            self._paths["sam"] = resolve_sam_checkpoint(config.sam_model_type, config.sam_checkpoint, config.download)
        if "clip" in stages or "pyramid" in stages:
            self._paths["clip"] = resolve_clip_weights(
                config.clip_model, config.clip_pretrained, config.clip_cache_dir, config.download
            )
        if "dino" in stages:
            self._paths["dino"] = resolve_dino_weights(config.dino_model, config.dino_weights, config.download)

    def build(self, stages: Sequence[str]) -> None:
        """Build now the models `stages` need."""
        if "masks" in stages:
            _ = self.mask_generator
        if "clip" in stages or "pyramid" in stages:
            _ = self.clip
        if "dino" in stages:
            _ = self.dino

    def _timed(self, name: str, build: Callable[[], Any]) -> Any:
        start = time.perf_counter()
        model = build()
        self._seconds["models"] = self._seconds.get("models", 0.0) + time.perf_counter() - start
        self.loaded.append(name)
        return model

    @property
    def mask_generator(self):
        if self._sam is None:
            c = self.config
            self._sam = self._timed(
                "sam",
                lambda: make_mask_generator(
                    build_sam(c.sam_model_type, self._paths.get("sam"), c.random_weights, c.seed, self.device),
                    c.mask_settings(),
                ),
            )
        return self._sam

    @property
    def clip(self):
        if self._clip is None:
            c = self.config
            self._clip = self._timed(
                "clip",
                lambda: build_clip(
                    c.clip_model,
                    c.clip_pretrained,
                    self._paths.get("clip"),
                    c.random_weights,
                    c.seed,
                    self.device,
                    c.clip_half,
                ),
            )
        return self._clip

    @property
    def dino(self):
        if self._dino is None:
            c = self.config
            self._dino = self._timed(
                "dino",
                lambda: build_dino(
                    c.dino_model, self._paths.get("dino"), c.dino_hub_dir, c.random_weights, c.seed, self.device
                ),
            )
            if self._dino.feature_dim < c.dino_dim:
                raise PreprocessError(
                    f"--dino-dim {c.dino_dim}: {c.dino_model} features have only {self._dino.feature_dim} dimensions"
                )
        return self._dino


def _image_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """[H, W, 3] uint8 -> [3, H, W] float32 in [0, 1] on device."""
    return torch.from_numpy(image).to(device).permute(2, 0, 1).float().div_(255.0)


def _dino_features(models: _Models, image: torch.Tensor, config: PreprocessConfig) -> torch.Tensor:
    """[h, w, C] DINO features of image [3, H, W] in [0, 1]."""
    grid = dino_grid(image.shape[1], image.shape[2], config.dino_short_side, DINO_PATCH_SIZE)
    return models.dino.features(image, grid)


def _progress(enabled: bool):
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description:<22}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )


# --------------------------------------------------------------------------------------------------------------
# The run


def preprocess_scene(
    config: PreprocessConfig,
    after_view: Optional[Callable[[int, str], None]] = None,
    shard_initializer: Optional[Callable[[], None]] = None,
) -> PreprocessReport:
    """Build (or resume) the semantic cache of `config.data`.

    Args:
        config: the settings.
        after_view: called as after_view(index, stem) once every stage of a view is on disk (tests use it to
            simulate an interruption).
        shard_initializer: with --jobs > 1, run first in every shard process (e.g. to register architectures).

    Returns:
        What was computed and reused, and the opened cache.

    Raises:
        PreprocessError / CacheError (ValueErrors): bad input or settings, missing weights; one line each.
    """
    validate_config(config)
    scene_dir = Path(config.data)
    views = scene_views(scene_dir)
    stems = [stem for stem, _ in views]
    shard = shard_of(config.shard) if config.shard is not None else None
    if config.jobs > 1:
        run_shards(config, min(config.jobs, len(views)), shard_initializer)  # then finalize: every view is on disk
    device = resolve_device(config.device)
    configs = stage_configs(config)
    extra: Dict[str, Any] = {
        "random_weights": config.random_weights,
        "device": str(device),
        "models": {
            "sam": config.sam_model_type,
            "clip": config.clip_model,
            "dino": config.dino_model if config.dino else None,
        },
    }
    if config.random_weights:
        extra["note"] = RANDOM_WEIGHTS_NOTE
    # The text tower that matches these image embeddings, recorded for the model, queries and evaluation.
    text_encoder = clip_text_encoder_spec(config.clip_model, config.clip_pretrained, config.random_weights, config.seed)
    # Before any model loads: the cache folder must be writable with room for the whole cache.
    sizes = [(f["height"], f["width"]) for f in map(image_fingerprint, (p for _, p in views)) if f is not None]
    sizes = [(min(h, config.max_height), w if h <= config.max_height else int(w * config.max_height / h))
             for h, w in sizes]  # fmt: skip
    expected = expected_cache_bytes(sizes, text_encoder.dim, config.dino_dim, config.pyramid_num_scales * config.pyramid,
                                    config.pyramid_grid_long_side, 64 if config.dino else 0)  # fmt: skip
    check_output_dir(scene_dir / config.cache_dir_name, expected, create=False)
    writer = CacheWriter(
        scene_dir,
        PRODUCER,
        configs,
        text_encoder,
        synthetic=False,
        dino_dim=config.dino_dim,
        cache_dir_name=config.cache_dir_name,
        extra=extra,
        overwrite=config.overwrite,
        scene_images=dict(views),
    )
    seconds: Dict[str, float] = {}
    warned: List[str] = []

    scene_pca: Optional[DinoPca] = None
    if "dino" in configs and config.dino_pca == "scene":
        scene_pca = DinoPca.load(writer.root / "dino" / PCA_FILE_NAME, writer.stage_hashes["dino"])
        # Files projected with a basis that is gone cannot be mixed with a new fit. Shards fit the same basis from
        # the same views (deterministic), and one shard's files may already be on disk while another starts.
        if scene_pca is None and shard is None:
            for path in (writer.root / "dino").glob("*.npy"):
                path.unlink()
    mine = set(stems[shard[0] :: shard[1]]) if shard is not None else set(stems)
    pending = {stage: {s for s in stems if s in mine and not writer.has_view(stage, s)} for stage in configs}
    if config.finalize_only:
        missing = {stage: len(todo) for stage, todo in pending.items() if todo}
        if missing:
            raise PreprocessError(f"--finalize-only: {sum(missing.values())} (view, stage) files are missing "
                                  f"({', '.join(f'{s} {n}' for s, n in missing.items())}); run the --shard jobs "
                                  f"that own them (or rerun without --finalize-only to compute them here)")  # fmt: skip
    reused = {stage: len(stems) - len(todo) for stage, todo in pending.items()}
    computed = {stage: 0 for stage in configs}
    stages_with_work = [s for s, todo in pending.items() if todo]
    models = _Models(config, device, stages_with_work, seconds)
    models.build(stages_with_work)

    with _progress(config.progress) as progress:
        if "dino" in configs and config.dino_pca == "scene" and scene_pca is None:
            start = time.perf_counter()
            indices = pca_fit_indices(len(views), config.dino_pca_views)
            task = progress.add_task("dino PCA fit", total=len(indices))
            accumulator = None
            for index in indices:
                image_t = _image_tensor(load_image(views[index][1], config.max_height), device)
                features = _dino_features(models, image_t, config)
                accumulator = accumulator or CovarianceAccumulator(features.shape[-1])
                accumulator.add(features)
                progress.advance(task)
            try:
                scene_pca = accumulator.fit(config.dino_dim)
            except ValueError as err:
                raise PreprocessError(
                    f"--dino-pca scene: {err}; use more views or a larger --dino-short-side"
                ) from None
            scene_pca.save(
                writer.root / "dino" / PCA_FILE_NAME, writer.stage_hashes["dino"], [views[i][0] for i in indices]
            )
            seconds["pca_fit"] = time.perf_counter() - start

        tasks = {stage: progress.add_task(f"{stage}", total=len(pending[stage])) for stage in configs}
        for index, (stem, path) in enumerate(views):
            todo = [stage for stage in configs if stem in pending[stage]]
            if todo:
                image = load_image(path, config.max_height)
                image_t = _image_tensor(image, device)
                id_map = None
                for stage in todo:
                    start = time.perf_counter()
                    if stage == "masks":
                        id_map, counts = generate_id_map(models.mask_generator, image, config.mask_settings())
                        if counts["painted"] == 0:
                            message = (
                                f"{path}: no SAM mask survived in view '{stem}' ({counts['proposals']} "
                                f"proposals); writing an all -1 id map with no embeddings (K = 0)"
                            )
                            warnings.warn(message, PreprocessWarning, stacklevel=2)
                            warned.append(message)
                        writer.write_view("masks", stem, id_map)
                    elif stage == "clip":
                        if id_map is None:
                            id_map = _kept_masks(writer, stem, image.shape[:2])
                        num_masks = int(id_map.max()) + 1
                        embeddings = embed_masks(
                            models.clip,
                            image_t,
                            torch.from_numpy(id_map.astype(np.int64)),
                            num_masks,
                            config.clip_batch_size,
                            BACKGROUNDS[config.clip_background],
                        )
                        writer.write_view("clip", stem, embeddings.numpy())
                    elif stage == "pyramid":
                        grid = grid_shape(image.shape[0], image.shape[1], config.pyramid_grid_long_side)
                        tiles = embed_pyramid(
                            models.clip,
                            image_t,
                            config.scales(),
                            grid,
                            config.clip_batch_size,
                            BACKGROUNDS[config.clip_background],
                        )
                        writer.write_view("pyramid", stem, tiles.numpy())
                    elif stage == "dino":
                        features = _dino_features(models, image_t, config)
                        if scene_pca is not None:
                            projected = scene_pca.project(features)
                        else:
                            accumulator = CovarianceAccumulator(features.shape[-1])
                            accumulator.add(features)
                            try:
                                projected = accumulator.fit(config.dino_dim).project(features)
                            except ValueError as err:
                                raise PreprocessError(
                                    f"{path}: --dino-pca view: {err}; use a larger "
                                    f"--dino-short-side or --dino-pca scene"
                                ) from None
                        writer.write_view("dino", stem, projected)
                    seconds[stage] = seconds.get(stage, 0.0) + time.perf_counter() - start
                    computed[stage] += 1
                    progress.advance(tasks[stage])
            if after_view is not None:
                after_view(index, stem)

    cache = writer.finalize(expected_stems=stems) if shard is None else None
    return PreprocessReport(
        cache=cache,
        computed=computed,
        reused=reused,
        seconds=seconds,
        models_loaded=list(models.loaded),
        warnings=warned,
    )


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


def _format_warning(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def entrypoint(argv: Optional[Sequence[str]] = None) -> None:
    """Console script `ilov3splat-preprocess`."""
    import tyro

    config = tyro.cli(PreprocessConfig, args=argv)
    warnings.formatwarning = _format_warning
    try:
        with one_line_errors():
            report = preprocess_scene(config)
    except KeyboardInterrupt:
        print("interrupted: finished views are kept; rerun the same command to resume", file=sys.stderr)
        sys.exit(130)
    cache = report.cache
    done = ", ".join(f"{s} {report.computed[s]} new / {report.reused[s]} kept" for s in report.computed)
    label = " (RANDOM WEIGHTS: for tests/timing only)" if config.random_weights else ""
    if cache is None:
        print(f"shard {config.shard}{label}: {done}; after every shard, run the same command with --finalize-only "
              f"instead of --shard")  # fmt: skip
        return
    print(f"wrote the semantic cache{label} of {len(cache.views)} views to {cache.root}: {done}")


if __name__ == "__main__":
    entrypoint()
