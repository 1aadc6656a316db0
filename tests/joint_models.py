"""Small models and inputs shared by the model tests: the joint model of the semantic render and step tests (lattice,
compiled losses: 150 seeded Gaussians, one 4-level hash grid, small heads; trained at step 6000 with no optimizers
or densification), its small language field, a test camera, a synthetic cached view and fixed semantic targets."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.scene_box import SceneBox

from ilov3splat_ns.data.datamanager import ViewSemantics
from ilov3splat_ns.data.targets import SampledTargets
from ilov3splat_ns.data.view_tensors import ViewTensorCache
from ilov3splat_ns.fields.encoding import MultiGridConfig
from ilov3splat_ns.fields.language_field import LanguageFieldConfig
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.ilov3splat_model import Ilov3SplatModelConfig, _sampled_semantic_terms, _semantic_terms
from ilov3splat_ns.kernels.compiled import CompiledFunction
from ilov3splat_ns.kernels.hash_grid import HashGridConfig

CLIP_DIM, DINO_DIM = 12, 5
"""The widths of `FixedTargets` (test_visible_language's model)."""


def small_language_field(recompute: bool = False) -> LanguageFieldConfig:
    """One 4-level hash grid (2^12 entries, 2 features) to a 6-d code."""
    grid = HashGridConfig(
        num_levels=4, features_per_level=2, log2_hashmap_size=12, base_resolution=4, max_resolution=32
    )
    return LanguageFieldConfig(grids=MultiGridConfig(grids=(grid,)), code_dim=6, hidden_dim=16, recompute=recompute)


def camera(width: int = 40, height: int = 30) -> Cameras:
    """Looks down -z from z = 2 at the origin (nerfstudio / OpenGL convention)."""
    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0]])[None]
    return Cameras(camera_to_worlds=c2w, fx=40.0, fy=40.0, cx=width / 2, cy=height / 2, width=width, height=height,
                   camera_type=CameraType.PERSPECTIVE)  # fmt: skip


def _unit(rng, *shape):
    v = rng.standard_normal(shape).astype(np.float32)
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float16)


def make_view(seed: int = 0, pyramid: bool = True, dino: bool = True, num_scales: int = 4) -> ViewCache:
    """A 30x40 view: 6 block masks over a -1 background, a pyramid with some empty tiles, a 1/4 DINO map."""
    rng = np.random.default_rng(seed)
    masks = -np.ones((30, 40), np.int16)
    for k in range(6):
        y, x = rng.integers(0, 25), rng.integers(0, 34)
        masks[y : y + rng.integers(3, 12), x : x + rng.integers(3, 12)] = k
    tiles = _unit(rng, num_scales, 5, 7, 24)
    tiles[:, 0, :3] = 0  # no embedding at those tiles
    return ViewCache(
        stem="frame_0", height=30, width=40, masks=masks, clip=_unit(rng, 6, 24),
        pyramid=tiles if pyramid else None,
        pyramid_scales=tuple(np.linspace(0.1, 0.6, num_scales).tolist()) if pyramid else None,
        dino=rng.standard_normal((8, 10, 5)).astype(np.float16) if dino else None,
    )  # fmt: skip


@dataclasses.dataclass
class FixedTargets:
    """Stands in for the data manager's ViewSemantics: random targets drawn from a fixed seed at every call."""

    seed: int = 3
    device: str = "cpu"

    def sample(self, pixel_uv, scale=None):
        generator = torch.Generator().manual_seed(self.seed)
        p = pixel_uv.shape[0]
        clip = torch.nn.functional.normalize(torch.randn(p, CLIP_DIM, generator=generator), dim=-1)
        masks = torch.randint(-1, 4, (p,), generator=generator)
        targets = (clip, torch.rand(p, generator=generator) > 0.2, masks, torch.randn(p, DINO_DIM, generator=generator))
        return SampledTargets(*(t.to(self.device) for t in targets))


def small_joint_model(device: str, stride: int, clip_dim: int = 12, semantic_pixels: int = 100,
                      perturb: bool = False, **overrides):  # fmt: skip
    """The model on `device` with `semantic_render_stride` = stride; `perturb` draws non-zero SH and varied scales
    (on the CPU, before the move: the same values on every device)."""
    grid = HashGridConfig(
        num_levels=4, features_per_level=2, log2_hashmap_size=12, base_resolution=4, max_resolution=32
    )
    generator = torch.Generator().manual_seed(0)
    points = (torch.rand(150, 3, generator=generator) - 0.5) * 0.8
    colors = torch.randint(0, 256, (150, 3), generator=generator).float()
    config = Ilov3SplatModelConfig(
        language_field=LanguageFieldConfig(grids=MultiGridConfig(grids=(grid,)), code_dim=6, hidden_dim=16),
        clip_dim=clip_dim, dino_dim=5, dino_code_dim=3, decoder_hidden_dim=16, decoder_hidden_layers=1,
        semantic_start_step=0, instance_ramp_steps=0, sh_degree=1, background_color="black",
        semantic_pixels=semantic_pixels, semantic_render_stride=stride, **overrides,
    )  # fmt: skip
    torch.manual_seed(1)
    model = config.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=4,
                         seed_points=(points, colors))  # fmt: skip
    if perturb:
        with torch.no_grad():
            g = torch.Generator().manual_seed(2)
            model.gauss_params["features_rest"].normal_(0, 0.2, generator=g)
            model.gauss_params["scales"].add_(0.4 * torch.randn(model.gauss_params["scales"].shape, generator=g))
    model = model.to(device)
    model.semantic_supervision = True
    model.train()
    model.step = 6000
    model.optimizers = {}
    model.strategy.step_pre_backward = lambda *args, **kwargs: None
    return model


def compiled_joint_model(device: str, compile_backend=None, stride: int = 2, clip_dim: int = 24):
    """A small joint model whose heads fit `make_view` (24-d CLIP, 5-d DINO) or `FixedTargets` (clip_dim 12);
    compiled with `compile_backend`."""
    model = small_joint_model(device, stride, clip_dim=clip_dim, semantic_pixels=300, semantic_compile="off")
    if compile_backend is not None:
        model._semantic_functions = (
            CountingFunction(_semantic_terms, "default", backend=compile_backend),
            CountingFunction(_sampled_semantic_terms, "default", backend=compile_backend),
        )
    return model


class CountingFunction(CompiledFunction):
    calls = 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return super().__call__(*args, **kwargs)


def view_semantics(device: str) -> ViewSemantics:
    return ViewSemantics(make_view(), 33, 43, device, 0.5, ViewTensorCache(1 << 24))
