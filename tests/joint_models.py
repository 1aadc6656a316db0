"""A small joint model for the tests of the semantic render and step (lattice, compiled losses): 150 seeded
Gaussians, one 4-level hash grid, small heads; trained at step 6000 with no optimizers or densification."""

from __future__ import annotations

import torch
from nerfstudio.data.scene_box import SceneBox

from ilov3splat_ns.fields.encoding import MultiGridConfig
from ilov3splat_ns.fields.language_field import LanguageFieldConfig
from ilov3splat_ns.ilov3splat_model import Ilov3SplatModelConfig
from ilov3splat_ns.kernels.hash_grid import HashGridConfig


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
