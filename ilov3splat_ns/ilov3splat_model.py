"""Ilov3Splat model: splatfacto's Gaussians, rendered by gsplat on CUDA or by the pure-PyTorch reference elsewhere.

This file wires components; the kernels live in `ilov3splat_ns.kernels`, the semantic heads in
`ilov3splat_ns.fields` and their losses in `ilov3splat_ns.losses`.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass, field
from typing import Callable, Dict, Literal, Optional, Tuple, Type, Union

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig, get_viewmat
from nerfstudio.utils.rich_utils import CONSOLE

from ilov3splat_ns.data.backdrop import BACKDROP_METADATA_KEY, Backdrop
from ilov3splat_ns.data.targets import pixel_centers_uv, sample_view_targets
from ilov3splat_ns.data.view_tensors import same_device
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.fields.language_field import LanguageFieldConfig
from ilov3splat_ns.fields.lifted_language import LiftedLanguage
from ilov3splat_ns.fields.semantic_heads import SemanticHeads, SemanticLossWeights, weighted_losses
from ilov3splat_ns.formats.cache_record import SEMANTICS_METADATA_KEY, SemanticsRecord
from ilov3splat_ns.kernels.backend import (
    blending_weight_sums,
    rasterize,
    resolve_backend,
    spherical_harmonics,
    visible_gaussians,
)
from ilov3splat_ns.kernels.compiled import CompiledFunction
from ilov3splat_ns.kernels.lattice import LATTICE_TILE_SIZE, PixelLattice, auto_stride, random_lattice
from ilov3splat_ns.losses import SemanticLossSchedule
from ilov3splat_ns.utils.cli import nerfstudio_boundary
from ilov3splat_ns.utils.progress import progress_callbacks

# torchvision's AlexNet checkpoint that torchmetrics' LPIPS downloads when it is constructed.
_LPIPS_ALEXNET_CHECKPOINT = "alexnet-owt-7be5be79.pth"


def lpips_weights_available() -> bool:
    """Whether LPIPS can be built without a download (its AlexNet backbone is in the torch hub cache)."""
    return os.path.exists(os.path.join(torch.hub.get_dir(), "checkpoints", _LPIPS_ALEXNET_CHECKPOINT))


LINEAGE_PREFIX = "ilov3splat_lineage:"
"""Key prefix of the per-Gaussian ancestor indices kept in the densification strategy's state (`start_lineage`)."""

_EAGER_VIEWMAT = getattr(get_viewmat, "_torchdynamo_orig_callable", get_viewmat)
"""splatfacto's get_viewmat without its torch.compile wrapper (same function)."""


class SemanticConfigError(Ilov3SplatError):
    """The model's semantic settings do not fit the scene's semantic cache."""


class _DisabledLPIPS(torch.nn.Module):
    """Stands in for LPIPS when its weights cannot be had; its value is dropped from the metrics."""

    def forward(self, *args, **kwargs) -> torch.Tensor:
        return torch.tensor(float("nan"))


@contextlib.contextmanager
def _lpips_disabled():
    """Make splatfacto's `populate_modules` build `_DisabledLPIPS` instead of downloading AlexNet."""
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = lambda *args, **kwargs: _DisabledLPIPS()  # type: ignore
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original


@dataclass
class Ilov3SplatModelConfig(SplatfactoModelConfig):
    """Ilov3Splat: splatfacto with a selectable rasterizer and (next) language, instance and DINO heads."""

    _target: Type = field(default_factory=lambda: Ilov3SplatModel)
    rasterizer_backend: Literal["auto", "gsplat", "reference"] = "auto"
    """Rasterizer: gsplat's CUDA kernels, the pure-PyTorch reference, or auto (gsplat on CUDA, reference otherwise)."""
    lpips_metric: Literal["auto", "on", "off"] = "auto"
    """LPIPS in eval metrics: auto = only when its AlexNet weights are already cached (no download is attempted)."""
    semantics: bool = True
    """Train the language, instance and DINO heads where the data manager supplies semantics (off: RGB only)."""
    language_source: Literal["field", "lifted"] = "field"
    """Per-Gaussian language and instance features: trained (the hash-grid field, learned features) or lifted onto a
    trained run's Gaussians without optimisation and stored with them (`ilov3splat-lift` writes such runs)."""
    lifted_rank: int = 64
    """Lifted runs: rows k of the basis the lifted language codes are written in (`fields/lifted_language.py`)."""
    lifted_pyramid_scales: Tuple[float, ...] = ()
    """Lifted runs: the cache's pyramid scales, one tile part of the code each (empty: mask part only)."""
    language_field: LanguageFieldConfig = field(default_factory=LanguageFieldConfig)
    """Hash grid at the Gaussian means and its compact, rasterised code."""
    clip_dim: Optional[int] = None
    """D_CLIP of the language head; default: the semantic cache's (set it only to insist on a width)."""
    instance_dim: int = 8
    """Width of the per-Gaussian instance feature (docs/method.md: 8)."""
    dino_code_dim: int = 8
    """Width of the per-Gaussian feature decoded to the DINO map."""
    dino_dim: Optional[int] = None
    """Width of the DINO head; default: the semantic cache's (authors' settings: PCA to 16)."""
    decoder_hidden_dim: int = 256
    """Hidden width of the per-pixel language decoder (authors' settings: 256)."""
    decoder_hidden_layers: int = 3
    """Hidden layers of the per-pixel language decoder (authors' settings: 3)."""
    semantic_start_step: int = 10000
    """Step at which the semantic losses start (authors' settings: 10k of 30k); before it, RGB only."""
    instance_ramp_steps: int = 2000
    """Steps over which the instance loss ramps in after the start (authors' settings: 2k)."""
    language_loss_weight: float = 0.1
    """Weight of the language Huber loss (authors' settings 0.1; the paper says 0.5)."""
    huber_delta: float = 1.25
    """Huber delta of the language loss (authors' settings)."""
    instance_loss_weight: float = 1.0
    """Weight of the instance contrastive loss (paper and authors: 1.0)."""
    instance_margin: float = 1.0
    """Margin gamma of the negative term (paper and authors: 1.0)."""
    instance_neg_weight: float = 1.0
    """Weight of the negative term (authors' settings 1.0 with mean reduction; the paper: 0.1 with sums)."""
    instance_reduction: Literal["mean", "paper"] = "mean"
    """Means over masks/pairs (authors' settings) or the paper's sums."""
    dino_loss_weight: float = 0.1
    """Weight of the DINO regulariser (authors' settings 0.1; the paper says 0.5)."""
    semantic_pixels: int = 4096
    """Pixels sampled per iteration for the per-pixel decoders and semantic losses."""
    train_scale_range: Tuple[float, float] = (0.05, 0.5)
    """Range of the tile fraction drawn per pixel to condition the language decoder (authors' settings)."""
    visible_only_language: bool = True
    """Evaluate the language field only at Gaussians the view's projection keeps (radii > 0), zeros elsewhere: the
    same render, losses and gradients, at a cost that scales with the visible Gaussians instead of all."""
    semantic_render_stride: int = 0
    """Render the semantic channels only on a lattice of every s-th pixel (a random offset per step) and sample the
    `semantic_pixels` there: one small rasterisation of exactly the image's values at those pixels
    (`kernels/lattice.py`) next to splatfacto's own RGB render. 0 = auto, the largest s whose lattice still holds
    `semantic_pixels` pixels and at least 16384 (so that the GPU has enough tiles to work on): lego-400 at full
    resolution 3, 1000x750 6, views under 2x16384 pixels 1; 1 = every pixel, RGB and features in one fused
    rasterisation (before this option)."""
    semantic_compile: Literal["auto", "off", "default", "reduce-overhead"] = "auto"
    """torch.compile the per-pixel decoders and semantic losses (forward and backward) into a few fused kernels:
    "default" or "reduce-overhead" (replayed as CUDA graphs, their outputs cloned so that the logged losses outlive
    the next step) as torch.compile's mode; auto = "default" on CUDA, off elsewhere. Falls back to eager, with one
    warning, where compiling fails."""
    opacity_reg_weight: float = 0.0
    """Weight of a penalty on the mean opacity of the Gaussians (0: off): Gaussians that no view needs fade and are
    culled, which empties weakly observed space in short runs."""
    seed_normal_scale: float = 1.0
    """Extent of each seed Gaussian along the seed cloud's local normal (PCA of its 16 nearest seeds), as a fraction
    of splatfacto's isotropic extent (the mean distance to 3 neighbours), which it keeps in the tangent plane;
    1: splatfacto's round seeds. Flat seeds keep a sparse surface thin: round ones make a slab whose splits leave a
    layer under it, which only views from below the surface's edge show (a skirt; docs/performance.md, "Scenes unlike the demo")."""
    background: Literal["auto", "learned", "splatfacto"] = "auto"
    """Colour behind the Gaussians: learned (one RGB parameter, initialised to the training images' border colour,
    used in training and evaluation: an open backdrop no geometry covers), splatfacto (background_color, random in
    training) or auto (learned for opaque images, splatfacto for images with alpha)."""


def rotation_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z; gsplat's order) of rotation matrices [N, 3, 3] (Shepperd's method)."""
    m = matrix
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    candidates = torch.stack([
        torch.stack([1 + trace, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], m[:, 0, 1] + m[:, 1, 0],
                     m[:, 0, 2] + m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                     m[:, 1, 2] + m[:, 2, 1]], -1),
        torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1],
                     1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
    ], 1)  # fmt: skip
    diagonal = torch.stack([trace, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    best = candidates[torch.arange(m.shape[0]), diagonal.argmax(-1)]  # the best-conditioned of the four
    return torch.nn.functional.normalize(best, dim=-1)


def compile_bucket(num_masks: int) -> int:
    """The mask-slot count the compiled instance loss runs with: K rounded up to 16, 32, 64, then to a multiple of
    64 (a few graph shapes for any view; the extra slots are empty masks, which weigh nothing)."""
    for size in (16, 32, 64):
        if num_masks <= size:
            return size
    return -(-num_masks // 64) * 64


def _semantic_terms(heads, weights, pixel_features, scale, clip_target, clip_valid, mask_ids, dino_target, num_masks,
                    with_instance):  # fmt: skip
    """Unweighted semantic loss terms at the sampled pixels, targets given (`SemanticHeads.loss_terms`)."""
    return heads.loss_terms(pixel_features, clip_target, clip_valid, mask_ids, dino_target, scale, weights, num_masks,
                            with_instance)  # fmt: skip


def _sampled_semantic_terms(heads, weights, pixel_features, rows, cols, H, W, scale, view, mask_weight, num_masks,
                            with_instance, with_dino):  # fmt: skip
    """`_semantic_terms` with the targets sampled from the view's tensors on the device (`sample_view_targets`)."""
    targets = sample_view_targets(view, pixel_centers_uv(rows, cols, H, W), scale, mask_weight)
    return heads.loss_terms(
        pixel_features, targets.clip_target, targets.clip_valid, targets.mask_ids,
        targets.dino_target if with_dino else None, scale, weights, num_masks, with_instance,
    )  # fmt: skip


def semantic_losses_at_pixels(
    heads: SemanticHeads, weights: SemanticLossWeights, functions: Tuple[CompiledFunction, CompiledFunction],
    pixel_features: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, H: int, W: int, scale: torch.Tensor,
    semantics, instance_factor: float,
) -> Dict[str, torch.Tensor]:  # fmt: skip
    """Weighted semantic losses of the rendered features [P, C] at image pixels (rows, cols) [P] of an H x W view.

    `semantics` samples the targets (the data manager's `ViewSemantics`, or anything with `sample`). `functions`:
    (`_semantic_terms`, `_sampled_semantic_terms`), compiled or eager. Compiled, and where the view's tensors are
    on the device, target sampling, decoders and losses run as one compiled graph.
    """
    terms, sampled = functions
    num_masks = getattr(semantics, "num_masks", None)
    if terms.compiled and num_masks is not None:
        num_masks = compile_bucket(num_masks)  # a few graph shapes; empty mask slots weigh nothing
    view = getattr(semantics, "tensors", None) if getattr(semantics, "tensor_cache", None) is not None else None
    if sampled.compiled and view is not None and same_device(semantics.device, pixel_features.device) and num_masks:
        # the view's mask embeddings padded to the bucket, so that views with different mask counts share a graph
        view = view._replace(clip=torch.nn.functional.pad(view.clip, (0, 0, 0, num_masks - view.clip.shape[0])))
        language, instance, dino = sampled(
            heads, weights, pixel_features, rows, cols, H, W, scale, view, semantics.mask_weight, num_masks,
            instance_factor > 0, view.dino is not None and weights.dino > 0,
        )  # fmt: skip
    else:
        # Normalised pixel centres: the cache is sampled at the render's resolution, whatever the downscale.
        # targets come back on the device of the pixel coordinates, i.e. the model's
        targets = semantics.sample(pixel_centers_uv(rows, cols, H, W), scale)
        dino_target = targets.dino_target if weights.dino > 0 else None
        language, instance, dino = terms(
            heads, weights, pixel_features, scale, targets.clip_target, targets.clip_valid, targets.mask_ids,
            dino_target, num_masks, instance_factor > 0,
        )  # fmt: skip
    return weighted_losses(language, instance, dino, weights, instance_factor)


def gradient_freeing_callbacks(attributes) -> list:
    """A callback that sets every optimiser group's gradients to None right after the optimiser step, where the
    next step's `zero_grad` would (groups without gradient accumulation only; their gradients are read by nothing
    in between). Until then they stay allocated through densification, evaluation and the viewer's renders: for the
    joint model the hash tables' 134 MB gradient and the per-Gaussian ones. Runs first after the iteration."""
    optimizers = getattr(attributes, "optimizers", None)
    if optimizers is None:
        return []
    accumulation = getattr(getattr(attributes, "trainer", None), "gradient_accumulation_steps", None) or {}

    def free_gradients(step: int) -> None:
        optimizers.zero_grad_some([name for name in optimizers.optimizers if accumulation.get(name, 1) == 1])

    return [TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], free_gradients)]


class Ilov3SplatModel(SplatfactoModel):
    """Ilov3Splat model: splatfacto's Gaussians plus language, instance and DINO heads, on gsplat or the reference.

    Args:
        config: Ilov3Splat configuration to instantiate the model.
    """

    config: Ilov3SplatModelConfig

    def populate_modules(self) -> None:
        self.lpips_enabled = self._resolve_lpips()
        # splatfacto builds the SH colours of seed points with a hard-coded `.cuda()`: hand it no colours and
        # initialise them here instead, on whatever device the model lives.
        seed_colors: Optional[torch.Tensor] = None
        if self.seed_points is not None and not self.config.random_init and self.seed_points[1].shape[0] > 0:
            seed_colors = self.seed_points[1]
            self.seed_points = (self.seed_points[0], seed_colors[:0])
        with contextlib.nullcontext() if self.lpips_enabled else _lpips_disabled():
            super().populate_modules()
        if seed_colors is not None:
            self.seed_points = (self.seed_points[0], seed_colors)
            self._init_colors_from_seed(seed_colors)
        if self.config.seed_normal_scale != 1.0 and self.seed_points is not None and not self.config.random_init:
            self._flatten_seeds(self.config.seed_normal_scale)
        self._populate_background(self.kwargs.get("metadata", {}).get(BACKDROP_METADATA_KEY))
        self.info: Dict = {}
        self._lineage_marks: Dict[str, torch.Tensor] = {}  # name -> the index `start_lineage` stored (unchanged since)
        # What the data manager's semantic cache recorded (nerfstudio hands the dataset metadata to the model);
        # None without a cache. A loaded checkpoint replaces it with the record the run was trained on.
        self.semantics_record: Optional[SemanticsRecord] = self.kwargs.get("metadata", {}).get(SEMANTICS_METADATA_KEY)
        self.semantic_supervision = self.semantics_record is not None
        self.semantic_heads: Optional[SemanticHeads] = None
        # A lifted run's language decoder (`language_source` "lifted") and the record of how it was lifted.
        self.lifted_language: Optional[LiftedLanguage] = None
        self.lift_record: Optional[Dict] = None
        # Extra outputs of a viewer camera, (camera, rgb [H, W, 3]) -> {name: [H, W, C]}: the pipeline's query panel
        # sets it (`evaluation/pipeline.py`); None: splatfacto's outputs only.
        self.camera_output_hook: Optional[Callable[[Cameras, torch.Tensor], Dict[str, torch.Tensor]]] = None
        if self.config.semantics:
            with nerfstudio_boundary():
                widths = self._semantic_widths()
            if widths is not None:
                self._populate_semantic_modules(*widths)

    def _populate_background(self, backdrop: Optional[Backdrop]) -> None:
        """The background mode (`background`) and the learned colour's parameter (logits; kept in every model so
        that checkpoints of either mode load)."""
        mode = self.config.background
        if mode == "auto":
            # RGBA images say where nothing is (splatfacto's random background teaches the Gaussians to leave it
            # empty); opaque images show a backdrop that the background colour, not Gaussians, should explain.
            mode = "learned" if backdrop is not None and not backdrop.alpha else "splatfacto"
        self.background_mode: str = mode
        initial = torch.tensor(backdrop.border_rgb if backdrop is not None else (0.5, 0.5, 0.5))
        self.background_logit = torch.nn.Parameter(torch.logit(initial.clamp(0.02, 0.98)))

    def _get_background_color(self) -> torch.Tensor:
        if self.background_mode == "learned":
            return torch.sigmoid(self.background_logit)
        return super()._get_background_color()

    def _semantic_widths(self) -> Optional[Tuple[int, int]]:
        """(clip_dim, dino_dim) of the heads: the cache's, checked against explicit flags; None = no heads."""
        cfg, record = self.config, self.semantics_record
        if record is None:
            if cfg.clip_dim is None:
                return None  # no cache and no width asked for: an RGB-only model
            return cfg.clip_dim, cfg.dino_dim or 16
        for flag, asked, cached in (("clip-dim", cfg.clip_dim, record.clip_dim), ("dino-dim", cfg.dino_dim,
                                                                               record.dino_dim)):  # fmt: skip
            if asked is not None and cached is not None and asked != cached:
                raise SemanticConfigError(
                    f"--pipeline.model.{flag} {asked} contradicts the semantic cache {record.cache_dir_name} "
                    f"({record.producer}, {flag.replace('-', '_')} {cached}); drop the flag (the cache's width is the "
                    f"default) or rebuild the cache"
                )
        return record.clip_dim, record.dino_dim or cfg.dino_dim or 16

    def _populate_semantic_modules(self, clip_dim: int, dino_dim: int) -> None:
        cfg = self.config
        num_points = self.gauss_params["means"].shape[0]
        if cfg.language_source == "lifted":
            # Values written by `ilov3splat-lift`, stored per Gaussian (pruned and loaded with them); no field to train.
            self.lifted_language = LiftedLanguage(cfg.lifted_rank, clip_dim, cfg.lifted_pyramid_scales)
            self.gauss_params["lifted_language"] = torch.nn.Parameter(
                torch.zeros(num_points, self.lifted_language.code_dim), requires_grad=False
            )
            self.gauss_params["instance_features"] = torch.nn.Parameter(torch.zeros(num_points, cfg.instance_dim))
            return
        # Near zero: a pixel's feature is a blend of many Gaussians, so per-Gaussian noise is never corrected and
        # would blur the clusters; a little noise still breaks the symmetry the margin term cannot break.
        self.gauss_params["instance_features"] = torch.nn.Parameter(torch.randn(num_points, cfg.instance_dim) * 0.01)
        self.gauss_params["dino_features"] = torch.nn.Parameter(torch.zeros(num_points, cfg.dino_code_dim))
        self.semantic_heads = SemanticHeads(
            language_field=cfg.language_field,
            clip_dim=clip_dim,
            instance_dim=cfg.instance_dim,
            dino_code_dim=cfg.dino_code_dim,
            dino_dim=dino_dim,
            decoder_hidden_dim=cfg.decoder_hidden_dim,
            decoder_hidden_layers=cfg.decoder_hidden_layers,
        )
        self.semantic_schedule = SemanticLossSchedule(start_step=cfg.semantic_start_step, ramp_steps=0)
        self.instance_schedule = SemanticLossSchedule(
            start_step=cfg.semantic_start_step, ramp_steps=cfg.instance_ramp_steps
        )
        self.loss_weights = SemanticLossWeights(
            language=cfg.language_loss_weight,
            instance=cfg.instance_loss_weight,
            dino=cfg.dino_loss_weight,
            huber_delta=cfg.huber_delta,
            margin=cfg.instance_margin,
            neg_weight=cfg.instance_neg_weight,
            reduction=cfg.instance_reduction,
        )

    def _resolve_lpips(self) -> bool:
        if self.config.lpips_metric == "on":
            return True
        if self.config.lpips_metric == "auto" and not lpips_weights_available():
            CONSOLE.log(
                "[yellow]LPIPS disabled: its AlexNet weights are not in the torch hub cache and cannot be downloaded "
                "(pass --pipeline.model.lpips-metric on once they are)."
            )
            return False
        return self.config.lpips_metric != "off"

    @torch.no_grad()
    def _flatten_seeds(self, normal_scale: float, neighbours: int = 16) -> None:
        """Orient each seed Gaussian to the local plane of its nearest seeds (PCA) and scale it by `normal_scale`
        along that plane's normal (`seed_normal_scale`)."""
        means = self.gauss_params["means"].data
        if means.shape[0] <= neighbours:
            return
        _, index = self.k_nearest_sklearn(means, neighbours)
        neighbourhood = means.cpu()[torch.from_numpy(index).long()]  # [N, k, 3]
        centred = neighbourhood - neighbourhood.mean(dim=1, keepdim=True)
        _, vectors = torch.linalg.eigh(centred.transpose(1, 2) @ centred)  # ascending: column 0 is the normal
        vectors[:, :, 2] = torch.linalg.cross(vectors[:, :, 0], vectors[:, :, 1])  # a rotation (det +1)
        self.gauss_params["quats"].data.copy_(rotation_to_quaternion(vectors).to(means.device))
        self.gauss_params["scales"].data[:, 0] += math.log(normal_scale)  # axis 0 of the rotation: the normal

    @torch.no_grad()
    def _init_colors_from_seed(self, seed_colors: torch.Tensor) -> None:
        """Splatfacto's colour initialisation from seed point colours (uint8-valued, [N, 3])."""
        rgb = seed_colors.float() / 255.0
        if self.config.sh_degree > 0:
            self.gauss_params["features_dc"].data.copy_(RGB2SH(rgb))
        else:
            CONSOLE.log("use color only optimization with sigmoid activation")
            self.gauss_params["features_dc"].data.copy_(torch.logit(rgb, eps=1e-10))
        self.gauss_params["features_rest"].data.zero_()

    def get_gaussian_param_groups(self) -> Dict[str, list]:
        return {name: [param] for name, param in self.gauss_params.items()}

    def get_param_groups(self) -> Dict[str, list]:
        groups = super().get_param_groups()
        if self.background_mode == "learned":
            groups["background"] = [self.background_logit]
        if self.semantic_heads is not None:
            groups["language_grid"] = list(self.semantic_heads.language_field.encoding.parameters())
            groups["semantic_mlps"] = (
                list(self.semantic_heads.language_field.to_code.parameters())
                + list(self.semantic_heads.language_decoder.parameters())
                + list(self.semantic_heads.dino_decoder.parameters())
            )
        return groups

    def get_training_callbacks(self, training_callback_attributes):
        if self.config.semantics and not self.semantic_supervision:
            CONSOLE.log("[yellow]No semantic supervision from the data manager: training the RGB model only.")
        elif self.semantics_record is not None:
            CONSOLE.log(
                f"Semantic heads sized from {self.semantics_record.cache_dir_name}: clip_dim "
                f"{self.semantics_record.clip_dim}, text encoder {self.semantics_record.text_encoder.describe()}"
            )
        callbacks = super().get_training_callbacks(training_callback_attributes)
        freeing = gradient_freeing_callbacks(training_callback_attributes)
        # RUN/progress.jsonl: loss and times per logged step, for live progress (the demo follows it).
        return freeing + callbacks + progress_callbacks(getattr(training_callback_attributes, "trainer", None))

    # ---------------------------------------------------------------------------------------------------------
    # The semantics record in every checkpoint

    def get_extra_state(self) -> Dict:
        """Saved in the checkpoint: the cache and text encoder this model was trained with (plain JSON types, so
        the weights-only loader reads it)."""
        state = {"semantics": self.semantics_record.to_json() if self.semantics_record is not None else None,
                 "background": self.background_mode}  # fmt: skip
        if self.lift_record is not None:
            state["lifted"] = self.lift_record  # how `ilov3splat-lift` made this run
        return state

    def set_extra_state(self, state) -> None:
        if isinstance(state, dict):
            # the mode the run was trained with (checkpoints from before the learned background: splatfacto's)
            self.background_mode = state.get("background", "splatfacto")
            self.lift_record = state.get("lifted")
        recorded = state.get("semantics") if isinstance(state, dict) else None
        if recorded is None:
            return
        with nerfstudio_boundary():
            self._restore_semantics_record(SemanticsRecord.from_json(recorded, "checkpoint"))

    def _restore_semantics_record(self, trained: SemanticsRecord) -> None:
        live = self.semantics_record
        if live is not None and (live.clip_dim, live.dino_dim) != (trained.clip_dim, trained.dino_dim):
            raise SemanticConfigError(
                f"the checkpoint was trained on cache {trained.cache_dir_name} (clip_dim {trained.clip_dim}, "
                f"dino_dim {trained.dino_dim}) but the scene's cache now has clip_dim {live.clip_dim}, dino_dim "
                f"{live.dino_dim}; restore that cache or retrain"
            )
        self.semantics_record = trained

    def semantics_active(self) -> bool:
        """Whether this training step renders and supervises the semantic features."""
        return (
            self.training
            and self.semantic_heads is not None
            and self.semantic_supervision
            and self.semantic_schedule.active(self.step)
        )

    def _gaussians_in_view(self) -> Dict[str, torch.Tensor]:
        """The Gaussian parameters to render, restricted to the crop box when one is set (viewer) and to the subset
        of `get_outputs_of_subset`."""
        crop_ids = None
        if self.crop_box is not None and not self.training:
            crop_ids = self.crop_box.within(self.means).squeeze()
        subset = getattr(self, "_render_subset", None)
        if subset is not None and not self.training:
            crop_ids = subset if crop_ids is None else crop_ids & subset
        params = dict(self.gauss_params.items())
        if crop_ids is not None:
            params = {name: value[crop_ids] for name, value in params.items()}
        return params

    @torch.no_grad()
    def get_outputs_of_subset(self, camera: Cameras, keep: torch.Tensor) -> Dict[str, Union[torch.Tensor, list]]:
        """`get_outputs` (eval mode) of the Gaussians `keep` (bool [N]) only: the render of a scene without the
        others (the viewer's Hide / Show only selection, the renders of ilov3splat-edit)."""
        if keep.shape != (self.num_points,):
            raise ValueError(f"keep must be a bool [N={self.num_points}] mask, got {tuple(keep.shape)}")
        self._render_subset = keep.to(self.device).bool()
        try:
            return self.get_outputs(camera.to(self.device))
        finally:
            self._render_subset = None

    def _camera_matrices(
        self, camera: Cameras, camera_to_world: torch.Tensor
    ) -> Tuple[torch.Tensor, torch.Tensor, int, int]:
        """gsplat's world-to-camera [1, 4, 4] and intrinsics [1, 3, 3] at the current training resolution, W, H."""
        scale_factor = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale_factor)
        # splatfacto's get_viewmat is torch.compile'd; outside training (viewer, eval, queries) its first call would
        # compile, and the viewer interrupts a render when the camera moves: an interrupt inside dynamo's compile
        # escapes the viewer's render loop as InternalTorchDynamoError and stops its render thread for good.
        viewmat = (get_viewmat if self.training else _EAGER_VIEWMAT)(camera_to_world)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        camera.rescale_output_resolution(scale_factor)  # type: ignore
        return viewmat, K, W, H

    @torch.no_grad()
    def render_channels(self, camera: Cameras, values: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Composite arbitrary per-Gaussian values [N, C] into one camera: ([H, W, C], alpha [H, W, 1]).

        The same geometry and compositing as the RGB render; used for selection masks and per-instance renders.
        """
        camera = camera.to(self.device)
        viewmat, K, W, H = self._camera_matrices(camera, camera.camera_to_worlds)
        render, alpha, _ = rasterize(
            means=self.means, quats=self.quats, scales=torch.exp(self.scales),
            opacities=torch.sigmoid(self.opacities).squeeze(-1), colors=values.to(self.device).float(),
            viewmats=viewmat, Ks=K, width=W, height=H, packed=False, rasterize_mode=self.config.rasterize_mode,
            backend=resolve_backend(self.config.rasterizer_backend, self.device),
        )  # fmt: skip
        return render[0], alpha[0]

    def blending_weight_sums(self, camera: Cameras, pixel_values: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Per Gaussian, the sum over the camera's pixels of its blending weight times `pixel_values` [H, W, C]
        (`kernels.backend.blending_weight_sums`): {"sums": [N, C], "means2d": [N, 2] projected means in pixels,
        "radii": [N] (0: culled)}; what `ilov3splat-lift` accumulates."""
        camera = camera.to(self.device)
        viewmat, K, W, H = self._camera_matrices(camera, camera.camera_to_worlds)
        sums, meta = blending_weight_sums(
            self.means, self.quats, torch.exp(self.scales), torch.sigmoid(self.opacities).squeeze(-1), viewmat, K, W,
            H, pixel_values, rasterize_mode=self.config.rasterize_mode,
            backend=resolve_backend(self.config.rasterizer_backend, self.device),
        )  # fmt: skip
        return {"sums": sums, "means2d": meta["means2d"][0].detach(), "radii": meta["radii"][0]}

    # ---------------------------------------------------------------------------------------------------------
    # What trained-run consumers (queries, evaluation, export, viewer) read; nothing else of the model is theirs.

    @torch.no_grad()
    def start_lineage(self, name: str) -> None:
        """Follow the Gaussians from now on under `name` (see `follow_lineage`). Call it where the Gaussians hold still
        (the training thread between iterations, or under the trainer's train lock)."""
        index = torch.arange(self.num_points, device=self.means.device)
        # gsplat's duplicate and split append a parent's entry of every tensor in the strategy state for each of its
        # children, and remove drops the entries of pruned Gaussians: an index stored there follows densification.
        self.strategy_state[LINEAGE_PREFIX + name] = index
        self._lineage_marks[name] = index

    def follow_lineage(self, name: str) -> Optional[torch.Tensor]:
        """[N] int64, for each current Gaussian the index of the Gaussian it descends from among those of the previous
        call (or of `start_lineage`), when densification or pruning changed the Gaussians since; None when they did
        not (or `name` was never started). Each call that returns the lineage restarts it from the current Gaussians.
        Call it where the Gaussians hold still."""
        current = self.strategy_state.get(LINEAGE_PREFIX + name)
        if current is None or current is self._lineage_marks.get(name):
            return None
        if current.shape[0] != self.num_points:  # replaced wholesale (a checkpoint loaded): nothing to follow
            self.stop_lineage(name)
            return None
        self.start_lineage(name)
        return current

    def stop_lineage(self, name: str) -> None:
        """Stop following the Gaussians under `name`."""
        self.strategy_state.pop(LINEAGE_PREFIX + name, None)
        self._lineage_marks.pop(name, None)

    @property
    def has_semantics(self) -> bool:
        """Whether the model carries the language, instance and DINO heads."""
        heads = self.semantic_heads is not None or self.lifted_language is not None
        return heads and "instance_features" in self.gauss_params

    @property
    def instance_features(self) -> torch.Tensor:
        """[N, instance_dim] per-Gaussian instance features; [N, 0] without semantic heads (nerfstudio's viewer reads
        every attribute of the model when it starts, so this must not raise)."""
        if "instance_features" not in self.gauss_params:
            return self.means.new_zeros(self.means.shape[0], 0)
        return self.gauss_params["instance_features"]

    @torch.no_grad()
    def language_codes(self, indices: Optional[torch.Tensor] = None) -> torch.Tensor:
        """[N, code_dim] per-Gaussian language codes (of the Gaussians `indices` [M] when given)."""
        if self.lifted_language is not None:
            codes = self.gauss_params["lifted_language"]
            return codes if indices is None else codes[indices]
        assert self.semantic_heads is not None
        means = self.means if indices is None else self.means[indices]
        return self.semantic_heads.language_field(means, self.scene_box.aabb)

    @torch.no_grad()
    def decode_language(self, codes: torch.Tensor, scale: float) -> torch.Tensor:
        """[M, clip_dim] unit CLIP-space embeddings of language codes [M, code_dim] at a tile scale."""
        if self.lifted_language is not None:
            return self.lifted_language(codes, float(scale))
        assert self.semantic_heads is not None
        return self.semantic_heads.language_decoder(codes, float(scale)).embedding

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, list]]:
        """Render one camera: RGB, accumulation and (at eval, or when asked) expected depth.

        Mirrors `SplatfactoModel.get_outputs` so the gsplat path costs the same; differs in the backend switch
        and in moving intrinsics to the model's device instead of `.cuda()`.
        """
        if not isinstance(camera, Cameras):
            CONSOLE.log("[red]get_outputs needs a Cameras object")
            return {}
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            camera_to_world = self.camera_optimizer.apply_to_camera(camera)
        else:
            camera_to_world = camera.camera_to_worlds

        params = self._gaussians_in_view()
        if params["means"].shape[0] == 0:
            return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)

        viewmat, K, W, H = self._camera_matrices(camera, camera_to_world)
        self.last_size = (H, W)

        if self.config.rasterize_mode not in ["antialiased", "classic"]:
            raise ValueError(f"Unknown rasterize_mode: {self.config.rasterize_mode}")
        render_mode = "RGB+ED" if (self.config.output_depth_during_training or not self.training) else "RGB"

        colors = torch.cat((params["features_dc"][:, None, :], params["features_rest"]), dim=1)
        if self.config.sh_degree > 0:
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            colors = torch.sigmoid(colors).squeeze(1)  # [N, 1, 3] -> [N, 3]
            sh_degree = None
        backend = resolve_backend(self.config.rasterizer_backend, self.device)  # the model moves after setup
        # activated once for every projection of the step (RGB render, visible set, lattice render): fewer launches
        scales, opacities = torch.exp(params["scales"]), torch.sigmoid(params["opacities"]).squeeze(-1)

        render_semantics = self.semantics_active()
        lattice = None
        if render_semantics:
            lattice = self._semantic_lattice(H, W)
        if render_semantics and lattice is None:
            # One rasterisation for colour and features: evaluate the view's SH colours first (as gsplat does
            # inside `rasterization`), then render them as plain channels next to the semantic features.
            if sh_degree is not None:
                # inv_ex: the same inverse without inv's singularity check, which on CUDA waits for the GPU
                camera_center = torch.linalg.inv_ex(viewmat).inverse[:, :3, 3]  # [1, 3]
                colors = spherical_harmonics(sh_degree, params["means"] - camera_center, colors, backend=backend)
                colors = torch.clamp_min(colors + 0.5, 0.0)
                sh_degree = None
            features = self._gaussian_features(params, scales, viewmat, K, W, H, backend)
            colors = torch.cat([colors, features], dim=-1)

        render, alpha, self.info = rasterize(
            means=params["means"],
            quats=params["quats"],
            scales=scales,
            opacities=opacities,
            colors=colors,
            viewmats=viewmat,  # [1, 4, 4]
            Ks=K,  # [1, 3, 3]
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=self.strategy.absgrad,
            rasterize_mode=self.config.rasterize_mode,
            backend=backend,
        )
        if self.training:
            self.strategy.step_pre_backward(
                self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info
            )

        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training:
            if camera.metadata is not None and "cam_idx" in camera.metadata:
                rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)

        depth = None
        if render_mode == "RGB+ED":
            depth = render[..., -1:]
            depth = torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0)

        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)

        outputs: Dict[str, Union[torch.Tensor, list]] = {
            "rgb": rgb.squeeze(0),
            "depth": depth,  # type: ignore[dict-item]
            "accumulation": alpha.squeeze(0),
            "background": background,
        }
        if render_semantics and lattice is None:
            outputs["semantic_features"] = render[0, ..., 3 : 3 + self.semantic_heads.feature_dim]  # [H, W, C]
        elif render_semantics:
            outputs["semantic_features"] = self._render_semantic_lattice(
                params, scales, opacities, viewmat, K, lattice, backend
            )
            outputs["semantic_lattice"] = lattice  # type: ignore[assignment]
        return outputs

    def _semantic_lattice(self, H: int, W: int) -> Optional[PixelLattice]:
        """This step's pixel lattice of the semantic render, or None to render the features at every pixel."""
        stride = self.config.semantic_render_stride
        if stride == 0:
            stride = auto_stride(H, W, self.config.semantic_pixels)
        stride = min(stride, H, W)
        return random_lattice(H, W, stride) if stride > 1 else None

    def _gaussian_features(self, params, scales, viewmat, K, W: int, H: int, backend, eps2d: float = 0.3):
        """[N, feature_dim] per-Gaussian semantic features for a render of this camera (language code only where the
        render's projection keeps the Gaussian, when `visible_only_language`); `scales` [N, 3]: exp of the
        parameters."""
        assert self.semantic_heads is not None
        visible = None
        if self.config.visible_only_language:
            # the render's own projection (same arguments), without tiles or pixels
            visible = visible_gaussians(
                params["means"], params["quats"], scales, viewmat, K, W, H, eps2d=eps2d,
                near_plane=0.01, far_plane=1e10, rasterize_mode=self.config.rasterize_mode, backend=backend,
            )  # fmt: skip
        return self.semantic_heads.gaussian_features(
            params["means"], params["instance_features"], params["dino_features"], self.scene_box.aabb, visible
        )

    def _render_semantic_lattice(self, params, scales, opacities, viewmat, K, lattice: PixelLattice, backend):
        """[h_l, w_l, feature_dim] semantic features rendered at the lattice's pixels only (`kernels/lattice.py`):
        the same values as the full render there, from a rasterisation of 1/s² of the pixels. Its projection is not
        handed to the densification strategy, which sees the RGB render's, as in splatfacto."""
        K_lattice, eps2d = lattice.intrinsics(K), lattice.eps2d(0.3)
        w_l, h_l = lattice.lattice_width, lattice.lattice_height
        features = self._gaussian_features(params, scales, viewmat, K_lattice, w_l, h_l, backend, eps2d=eps2d)
        render, _, _ = rasterize(
            means=params["means"], quats=params["quats"], scales=scales, opacities=opacities, colors=features,
            viewmats=viewmat, Ks=K_lattice, width=w_l, height=h_l, packed=False, near_plane=0.01, far_plane=1e10,
            eps2d=eps2d, render_mode="RGB", sparse_grad=False, absgrad=False,
            rasterize_mode=self.config.rasterize_mode, tile_size=LATTICE_TILE_SIZE, backend=backend,
        )  # fmt: skip
        return render[0]

    def get_outputs_for_camera(self, camera: Cameras, obb_box=None) -> Dict[str, torch.Tensor]:
        """Splatfacto's render of one camera, plus what `camera_output_hook` adds (the query panel's `relevancy`,
        `selection` and `instances` while a query is set in the viewer; nothing without a query)."""
        outputs = super().get_outputs_for_camera(camera, obb_box)
        if self.camera_output_hook is not None:
            outputs.update(self.camera_output_hook(camera, outputs["rgb"]))
        return outputs

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.config.opacity_reg_weight > 0 and self.training:
            loss_dict["opacity_reg"] = self.config.opacity_reg_weight * torch.sigmoid(self.opacities).mean()
        if "semantic_features" in outputs and "semantics" in batch:
            loss_dict.update(
                self._semantic_losses(outputs["semantic_features"], batch["semantics"], outputs.get("semantic_lattice"))
            )
        return loss_dict

    def _semantic_losses(
        self, feature_map: torch.Tensor, semantics, lattice: Optional[PixelLattice] = None
    ) -> Dict[str, torch.Tensor]:
        """Semantic losses at `semantic_pixels` random pixels of the rendered [H, W, C] feature map (or of the
        [h_l, w_l, C] map rendered on `lattice`)."""
        assert self.semantic_heads is not None
        h, w = feature_map.shape[:2]
        count = min(self.config.semantic_pixels, h * w)
        if 8 * count <= h * w:
            # With replacement, O(count) on the device; repeats are rare (expected count² / 2HW: 11 of 4096 at
            # 1000x750) and harmless for these means.
            pixels = torch.randint(h * w, (count,), device=self.device)
        else:
            pixels = torch.randperm(h * w, device=self.device)[:count]
        map_rows, map_cols = pixels // w, pixels % w
        if lattice is None:
            rows, cols, H, W = map_rows, map_cols, h, w
        else:
            rows, cols = lattice.image_pixels(map_rows, map_cols)
            H, W = lattice.height, lattice.width
        low, high = self.config.train_scale_range
        scale = low + (high - low) * torch.rand(count, device=self.device)
        # gathered outside the compiled graphs: the lattice's size varies with its offset, the gathered [P, C] not
        pixel_features = feature_map[map_rows, map_cols]
        return semantic_losses_at_pixels(
            self.semantic_heads, self.loss_weights, self._semantic_terms_functions(), pixel_features, rows, cols, H, W,
            scale, semantics, self.instance_schedule.factor(self.step),
        )  # fmt: skip

    def _semantic_terms_functions(self) -> Tuple[CompiledFunction, CompiledFunction]:
        """The two functions of the semantic losses (targets given / sampled from the view's tensors), compiled or
        eager by `semantic_compile`, made once on the device training runs on."""
        functions = getattr(self, "_semantic_functions", None)
        if functions is None:
            mode = self._semantic_compile_mode()
            functions = (
                CompiledFunction(_semantic_terms, mode, name="the semantic losses"),
                CompiledFunction(_sampled_semantic_terms, mode, name="the semantic targets and losses"),
            )
            self._semantic_functions = functions
        return functions

    def _semantic_compile_mode(self) -> Optional[str]:
        """torch.compile mode of the semantic losses on this model's device (None: eager)."""
        mode = self.config.semantic_compile
        if mode == "auto":
            return "default" if self.device.type == "cuda" else None
        return None if mode == "off" else mode

    def get_image_metrics_and_images(
        self, outputs: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, torch.Tensor]]:
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if not self.lpips_enabled:
            metrics.pop("lpips", None)
            metrics.pop("cc_lpips", None)
        return metrics, images
