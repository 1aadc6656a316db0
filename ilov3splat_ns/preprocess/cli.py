"""`ilov3splat-preprocess`: a scene's semantic cache from SAM, CLIP and DINOv2 (docs/method.md §1).

    ilov3splat-preprocess --data SCENE [--device auto|cuda|cpu] [--sam-model-type vit_h ...]
    ilov3splat-preprocess --data SCENE --jobs N                            # N local shard processes, then finalize
    ilov3splat-preprocess --data SCENE --executor submitit --shards N ...  # a SLURM array job, then finalize

Per view and stage (docs/cache_layout.md; the stage table: `stages.py`): SAM "whole" masks painted into an id map (`sam_masks.py`), CLIP of
each mask's crop and of a multi-scale tile pyramid (`clip_embeddings.py`), DINOv2 patch features reduced by a
per-scene PCA (`dino_features.py`). Each (view, stage) file is written atomically as soon as it is computed, so
an interrupted run resumes where it stopped; a changed setting invalidates only the stages it enters (per-stage
config hashes of `CacheWriter`). Models are loaded only for stages with work left, and at most one view's
images / masks / features are in memory (the scene PCA holds a C×C covariance).
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Sequence, Tuple

import torch

from ilov3splat_ns.encoders.clip import build_clip, clip_text_encoder_spec, resolve_clip_weights
from ilov3splat_ns.formats.cache_layout import (
    DEFAULT_CACHE_DIR_NAME,
    PREPROCESS_COMMAND,
    CacheError,
    check_stem,
    image_fingerprint,
    transforms_frame_paths,
)
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.cache_writer import CacheWriter, ShardJob, open_cache_writer
from ilov3splat_ns.preprocess.clip_embeddings import (
    pyramid_scales,
)
from ilov3splat_ns.preprocess.models import (
    DINO_PATCH_SIZE,
    PreprocessError,
    build_dino,
    build_sam,
    resolve_device,
    resolve_dino_weights,
    resolve_sam_checkpoint,
)
from ilov3splat_ns.preprocess.sam_masks import MaskGeneratorSettings, make_mask_generator
from ilov3splat_ns.preprocess.stages import (
    PREPROCESS_STAGES,
    PreprocessWarning,
    StageRun,
    StageView,
    active_stages,
    image_tensor,
    load_image,
    stage_configs,
)
from ilov3splat_ns.utils.cli import check_finite_options, one_line_errors
from ilov3splat_ns.utils.jobs import JobError, SlurmConfig

PRODUCER = "preprocess"
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
RANDOM_WEIGHTS_NOTE = (
    "RANDOM WEIGHTS (--random-weights): models randomly initialised, for tests/timing only; "
    "these semantics are meaningless"
)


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
    executor: Literal["local", "submitit"] = "local"
    """Job engine: local (this process, or --jobs processes) or submitit (an array job of --shards, then finalize)."""
    shards: int = 1
    """--executor submitit: view shards of the array job (shard i computes views i, i+N, ...)."""
    slurm: SlurmConfig = field(default_factory=SlurmConfig)
    """Resources and submitit folder of the jobs (--executor submitit)."""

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

    def validate(self) -> None:
        """The options' ranges, checked here where they are declared (by `preprocess_scene`, before any work);
        raise PreprocessError naming the flag and its valid range."""

        def need(condition: bool, flag: str, rule: str) -> None:
            if not condition:
                raise PreprocessError(f"{flag} {getattr(self, flag[2:].replace('-', '_'))!r}: {rule}")

        check_finite_options(self)
        # IoU thresholds of the duplicate removals, and SAM's score filters: SAM's predicted IoU and stability
        # scores lie in [0, 1], so a threshold above 1 keeps no mask in any view (and one below 0 means nothing).
        for flag in ("--sam-box-nms-thresh", "--sam-crop-nms-thresh", "--mask-nms-iou-thresh",
                     "--mask-nms-inner-thresh", "--sam-pred-iou-thresh", "--sam-stability-score-thresh"):  # fmt: skip
            need(0.0 <= getattr(self, flag[2:].replace("-", "_")) <= 1.0, flag, "must be in [0, 1]")
        # Scores (stability x predicted IoU) are at most 1; a negative threshold keeps every mask.
        need(self.mask_nms_score_thresh < 1.0, "--mask-nms-score-thresh", "must be below 1 (scores are in [0, 1])")
        need(self.sam_min_mask_region_area >= 0, "--sam-min-mask-region-area", "must be >= 0")
        need(self.mask_min_visible_pixels >= 0, "--mask-min-visible-pixels", "must be >= 0")

        need(self.max_height >= 8, "--max-height", "must be at least 8")
        need(self.jobs >= 1, "--jobs", "must be at least 1")
        need(self.shards >= 1, "--shards", "must be at least 1")
        if self.executor == "local":
            need(self.shards == 1, "--shards", "is for --executor submitit; use --jobs N for local processes")
        else:
            need(self.jobs == 1, "--jobs", "is for --executor local; use --shards N with --executor submitit")
            need(self.shard is None, "--shard", "--executor submitit submits every shard itself; drop --shard")
            need(not self.finalize_only, "--finalize-only", "--executor submitit finalizes itself; drop it")
            self.slurm.validate()
        if self.shard is not None:
            shard_of(self.shard)
            need(self.jobs == 1, "--jobs", "runs the shards itself; drop --shard")
            need(not self.finalize_only, "--finalize-only", "finalizes after the shards; drop --shard")
        need(self.sam_points_per_side >= 1, "--sam-points-per-side", "must be at least 1")
        need(self.sam_points_per_batch >= 1, "--sam-points-per-batch", "must be at least 1")
        need(self.sam_crop_n_layers >= 0, "--sam-crop-n-layers", "must be >= 0")
        need(self.sam_crop_n_points_downscale_factor >= 1, "--sam-crop-n-points-downscale-factor", "must be >= 1")
        need(self.clip_batch_size >= 1, "--clip-batch-size", "must be at least 1")
        if self.pyramid:
            need(self.pyramid_num_scales >= 1, "--pyramid-num-scales", "must be at least 1")
            need(0 < self.pyramid_min_scale <= 1, "--pyramid-min-scale", "must be in (0, 1]")
            need(0 < self.pyramid_max_scale <= 1, "--pyramid-max-scale", "must be in (0, 1]")
            need(
                self.pyramid_num_scales == 1 or self.pyramid_min_scale < self.pyramid_max_scale,
                "--pyramid-max-scale",
                "must exceed --pyramid-min-scale when there are several scales",
            )
            need(self.pyramid_grid_long_side >= 1, "--pyramid-grid-long-side", "must be at least 1")
        if self.dino:
            need(self.dino_dim >= 1, "--dino-dim", "must be at least 1")
            need(self.dino_short_side >= DINO_PATCH_SIZE, "--dino-short-side", f"must be at least {DINO_PATCH_SIZE}")
            need(self.dino_pca_views >= 1, "--dino-pca-views", "must be at least 1")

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


def _preprocess_job(config: PreprocessConfig, initializer: Optional[Callable[[], None]]) -> Dict[str, Any]:
    """One job of --executor submitit (a shard, or the finalize step): what it computed and kept, and its
    warnings (plain data: the result travels back as a pickle)."""
    if initializer is not None:
        initializer()
    report = preprocess_scene(config)
    return {"computed": report.computed, "reused": report.reused, "seconds": report.seconds,
            "models_loaded": report.models_loaded, "warnings": report.warnings}  # fmt: skip


def jobs_folder(config: PreprocessConfig) -> Path:
    """submitit's folder of --executor submitit: --slurm.folder, else SCENE/<cache-dir-name>_jobs/."""
    scene = Path(config.data).resolve()
    return Path(config.slurm.folder).resolve() if config.slurm.folder else scene / f"{config.cache_dir_name}_jobs"


def submit_shard_jobs(
    config: PreprocessConfig, count: int, initializer: Optional[Callable[[], None]] = None
) -> PreprocessReport:
    """--executor submitit: one array job of `count` --shard jobs, then the --finalize-only job after them
    (on SLURM queued at once with `afterok` on the array; submitit's local executor has no dependencies, so there
    the finalize job is submitted once every shard has succeeded). Waits for the jobs; a stopped submitter
    cancels its local jobs, while SLURM jobs run on (a rerun resumes from what they wrote).

    Raises:
        PreprocessError: one line naming each failed or cancelled shard, its error and its log; the views that
            were finished are kept and the same command resumes.
    """
    from ilov3splat_ns.utils.jobs import cancel_local, failed_jobs, job_failure, make_executor, submit_after

    scene = Path(config.data).resolve()
    folder = jobs_folder(config)
    single = dict(data=scene, executor="local", shards=1, jobs=1, progress=False)
    shards = [dataclasses.replace(config, shard=f"{i}/{count}", **single) for i in range(count)]
    finalize = dataclasses.replace(config, finalize_only=True, **single)
    names = [f"shard {shard.shard}" for shard in shards]
    executor = make_executor(config.slurm, folder, f"preprocess-{scene.name}")
    jobs = executor.map_array(_preprocess_job, shards, [initializer] * count)
    print(f"submitted {count} shard job(s) of {scene} ({', '.join(str(job.job_id) for job in jobs)}); "
          f"submitit folder and per-job logs: {folder}", file=sys.stderr)  # fmt: skip
    submitted = list(jobs)
    try:
        # the finalize step reads files and writes the manifest: no GPU
        finalizer = make_executor(config.slurm, folder, f"preprocess-{scene.name}-finalize", gpus_per_node=0)
        try:
            final = submit_after(finalizer, jobs, names, _preprocess_job, finalize, initializer)
        except JobError as err:
            raise PreprocessError(_failed_line(count, str(err))) from None
        submitted.append(final)
        failure = job_failure(final, "finalize")
        if failure is not None:  # on SLURM a failed shard cancels the finalize job: name the shard
            raise PreprocessError(_failed_line(count, "; ".join(failed_jobs(jobs, names) or [failure])))
        results = [job.result() for job in jobs]
        final.result()
    except BaseException:
        cancel_local(submitted)
        raise
    for result in results:
        for message in result["warnings"]:
            warnings.warn(message, PreprocessWarning)
    total = {key: {stage: sum(r[key][stage] for r in results) for stage in results[0][key]}
             for key in ("computed", "reused")}  # fmt: skip
    seconds: Dict[str, float] = {}
    for result in results:
        for stage, value in result["seconds"].items():
            seconds[stage] = seconds.get(stage, 0.0) + value
    return PreprocessReport(
        cache=SemanticCache.open(scene, config.cache_dir_name),
        computed=total["computed"],
        reused=total["reused"],
        seconds=seconds,
        models_loaded=sorted({model for r in results for model in r["models_loaded"]}),
        warnings=[message for r in results for message in r["warnings"]],
    )


def _failed_line(count: int, failures: str) -> str:
    return (f"--executor submitit --shards {count}: {failures}; the finished views are kept, rerun the same command "
            f"to resume")  # fmt: skip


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
        needed = _models_of(stages)
        if "sam" in needed:
            self._paths["sam"] = resolve_sam_checkpoint(config.sam_model_type, config.sam_checkpoint, config.download)
        if "clip" in needed:
            self._paths["clip"] = resolve_clip_weights(
                config.clip_model, config.clip_pretrained, config.clip_cache_dir, config.download
            )
        if "dino" in needed:
            self._paths["dino"] = resolve_dino_weights(config.dino_model, config.dino_weights, config.download)

    def build(self, stages: Sequence[str]) -> None:
        """Build now the models `stages` need."""
        needed = _models_of(stages)
        if "sam" in needed:
            _ = self.mask_generator
        if "clip" in needed:
            _ = self.clip
        if "dino" in needed:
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


def _models_of(stages: Sequence[str]) -> set:
    """The models ("sam", "clip", "dino") the named stages need (the stage table says which)."""
    return {model for stage in PREPROCESS_STAGES if stage.name in stages for model in stage.models}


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


def shard_settings(config: PreprocessConfig) -> Dict[str, Any]:
    """Flag -> value of every option that can enter a stage's files: what a --shard job records and names when
    another shard's differ (run-only options such as the device, batch sizes and progress are left out)."""
    return {
        "--" + f.name.replace("_", "-"): getattr(config, f.name)
        for f in dataclasses.fields(config)
        if f.name not in _RUN_ONLY_OPTIONS
    }


_RUN_ONLY_OPTIONS = frozenset(
    {"data", "cache_dir_name", "device", "download", "progress", "overwrite", "shard", "finalize_only", "jobs",
     "executor", "shards", "slurm", "sam_points_per_batch", "clip_batch_size", "clip_half", "clip_cache_dir"}
)  # fmt: skip


# --------------------------------------------------------------------------------------------------------------
# The run


def preprocess_scene(
    config: PreprocessConfig,
    after_view: Optional[Callable[[int, str], None]] = None,
    shard_initializer: Optional[Callable[[], None]] = None,
) -> PreprocessReport:
    """Build (or resume) the semantic cache of `config.data`.

    Args:
        config: the settings (range-checked first: `PreprocessConfig.validate`).
        after_view: called as after_view(index, stem) once every stage of a view is on disk (tests use it to
            simulate an interruption).
        shard_initializer: with --jobs > 1, run first in every shard process (e.g. to register architectures).

    Returns:
        What was computed and reused, and the opened cache.

    Raises:
        PreprocessError / CacheError (ValueErrors): bad input or settings, missing weights; one line each.
    """
    config.validate()
    views = scene_views(Path(config.data))
    stems = [stem for stem, _ in views]
    shard = shard_of(config.shard) if config.shard is not None else None
    if config.executor == "submitit":
        return submit_shard_jobs(config, min(config.shards, len(views)), shard_initializer)
    if config.jobs > 1:
        run_shards(config, min(config.jobs, len(views)), shard_initializer)  # then finalize: every view is on disk
    device = resolve_device(config.device)
    stages = active_stages(config)
    run = StageRun(config, _open_writer(config, views, device, shard), shard, views, device, {}, [])
    for stage in stages:
        if stage.open is not None:
            stage.open(run)

    mine = set(stems[shard[0] :: shard[1]]) if shard is not None else set(stems)
    pending = {s.name: {v for v in stems if v in mine and not run.writer.has_view(s.name, v)} for s in stages}
    if config.finalize_only:
        missing = {stage: len(todo) for stage, todo in pending.items() if todo}
        if missing:
            raise PreprocessError(f"--finalize-only: {sum(missing.values())} (view, stage) files are missing "
                                  f"({', '.join(f'{s} {n}' for s, n in missing.items())}); run the --shard jobs "
                                  f"that own them (or rerun without --finalize-only to compute them here)")  # fmt: skip
    reused = {stage: len(mine) - len(todo) for stage, todo in pending.items()}  # this job's views only
    computed = {stage: 0 for stage in pending}
    stages_with_work = [stage for stage, todo in pending.items() if todo]
    run.models = _Models(config, device, stages_with_work, run.seconds)
    run.models.build(stages_with_work)

    with _progress(config.progress) as progress:
        for stage in stages:
            if stage.prepare is not None:
                stage.prepare(run, progress)
        tasks = {stage.name: progress.add_task(stage.name, total=len(pending[stage.name])) for stage in stages}
        for index, (stem, path) in enumerate(views):
            todo = [stage for stage in stages if stem in pending[stage.name]]
            if todo:
                image = load_image(path, config.max_height)
                view = StageView(stem, path, image, image_tensor(image, device))
                for stage in todo:
                    start = time.perf_counter()
                    run.writer.write_view(stage.name, stem, stage.compute(run, view))
                    run.seconds[stage.name] = run.seconds.get(stage.name, 0.0) + time.perf_counter() - start
                    computed[stage.name] += 1
                    progress.advance(tasks[stage.name])
            if after_view is not None:
                after_view(index, stem)

    cache = run.writer.finalize(expected_stems=stems) if shard is None else None
    return PreprocessReport(
        cache=cache,
        computed=computed,
        reused=reused,
        seconds=run.seconds,
        models_loaded=list(run.models.loaded),
        warnings=run.warned,
    )


def _open_writer(
    config: PreprocessConfig, views: List[Tuple[str, Path]], device: torch.device, shard: Optional[Tuple[int, int]]
) -> CacheWriter:
    """The cache writer of this run, after the up-front checks (room, permissions, the other shards' settings)."""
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
    sizes = [(f["height"], f["width"]) for f in map(image_fingerprint, (p for _, p in views)) if f is not None]
    sizes = [(min(h, config.max_height), w if h <= config.max_height else int(w * config.max_height / h))
             for h, w in sizes]  # fmt: skip
    if shard is not None:
        label = f"--shard {config.shard}"
    else:
        label = "--finalize-only" if config.finalize_only else PREPROCESS_COMMAND
    return open_cache_writer(
        Path(config.data),
        PRODUCER,
        stage_configs(config),
        text_encoder,
        view_sizes=sizes,
        synthetic=False,
        dino_dim=config.dino_dim,
        dino_long_side=64,
        cache_dir_name=config.cache_dir_name,
        extra=extra,
        overwrite=config.overwrite,
        scene_images=dict(views),
        job=ShardJob(label, *(shard or (None, None)), settings=shard_settings(config)),
    )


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
