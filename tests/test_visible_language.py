"""The language field evaluated only at visible Gaussians, and recomputed in the backward: same losses and
gradients as evaluating every Gaussian and keeping the activations (CPU, reference rasterizer)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from joint_models import CLIP_DIM, DINO_DIM, FixedTargets, camera, small_language_field
from nerfstudio.data.scene_box import SceneBox

from ilov3splat_ns.fields.language_field import LanguageField
from ilov3splat_ns.ilov3splat_model import Ilov3SplatModelConfig
from ilov3splat_ns.kernels.backend import visible_gaussians


def make_model(visible_only: bool, recompute: bool = True, device: str = "cpu"):
    """120 Gaussians around the origin in view, 40 beside the view and 40 behind the camera (culled)."""
    generator = torch.Generator().manual_seed(0)
    inside = (torch.rand(120, 3, generator=generator) - 0.5) * 0.6
    beside = (torch.rand(40, 3, generator=generator) - 0.5) * 0.3 + torch.tensor([3.0, 0.0, 0.0])
    behind = (torch.rand(40, 3, generator=generator) - 0.5) * 0.3 + torch.tensor([0.0, 0.0, 2.6])
    points = torch.cat([inside, beside, behind])
    colors = torch.randint(0, 256, (points.shape[0], 3), generator=generator).float()
    config = Ilov3SplatModelConfig(
        language_field=small_language_field(recompute), clip_dim=CLIP_DIM, dino_dim=DINO_DIM, dino_code_dim=3,
        decoder_hidden_dim=16, decoder_hidden_layers=1, semantic_start_step=0, instance_ramp_steps=0, sh_degree=1,
        background_color="black", semantic_pixels=200, visible_only_language=visible_only,
    )  # fmt: skip
    torch.manual_seed(1)  # the same heads for every variant
    model = config.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=4,
                         seed_points=(points, colors))  # fmt: skip
    model = model.to(device)
    model.semantic_supervision = True
    model.train()
    model.step = 6000  # full resolution
    model.optimizers = {}
    model.strategy.step_pre_backward = lambda *args, **kwargs: None
    return model


def step(model):
    """Semantic losses of one render and the gradients of their sum w.r.t. every parameter."""
    torch.manual_seed(4)  # the sampled pixels and scales
    outputs = model.get_outputs(camera().to(model.device))
    losses = model._semantic_losses(
        outputs["semantic_features"], FixedTargets(device=str(model.device)), outputs.get("semantic_lattice")
    )
    total = sum(losses.values())
    params = {name: p for name, p in model.named_parameters() if p.requires_grad}  # not LPIPS's frozen AlexNet
    grads = torch.autograd.grad(total, list(params.values()), allow_unused=True)
    return {k: v.detach() for k, v in losses.items()}, dict(zip(params, grads))


@pytest.mark.parametrize(
    "device",
    ["cpu", pytest.param("cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(),
                                                                            reason="needs a CUDA device")])],
)  # fmt: skip
def test_visible_only_language_field_gives_the_same_losses_and_gradients(device):
    # CPU: reference rasterizer and hash grid; CUDA: gsplat's projection and render, the Triton hash grid
    full_model = make_model(visible_only=False, device=device)
    visible_model = make_model(visible_only=True, device=device)
    calls = []
    field = visible_model.semantic_heads.language_field
    field.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    full_losses, full_grads = step(full_model)
    visible_losses, visible_grads = step(visible_model)
    # the field ran on the projected Gaussians only: the 120 in view, none of the 80 culled ones
    n = full_model.means.shape[0]
    assert len(calls) == 1 and 100 <= calls[0] <= 120 < n
    assert set(full_losses) == {"language_loss", "instance_loss", "dino_loss"}
    # gsplat's backward accumulates with atomics in no fixed order: last-bit differences on CUDA
    rtol, atol = (1e-5, 1e-7) if device == "cpu" else (1e-4, 1e-6)
    for name, value in full_losses.items():
        torch.testing.assert_close(visible_losses[name], value, rtol=rtol, atol=atol)
        assert value > 0
    for name, grad in full_grads.items():
        if grad is None:
            assert visible_grads[name] is None, name
            continue
        torch.testing.assert_close(visible_grads[name], grad, rtol=rtol, atol=atol, msg=name)
    grid_grad = full_grads["semantic_heads.language_field.encoding.grids.0.params"]
    assert grid_grad.count_nonzero() > 0


def test_visible_gaussians_is_the_renders_projection():
    # The culled set is the rasterizer's own: radii == 0 there, and exactly those get no colour gradient.
    model = make_model(visible_only=True)
    cam = camera()
    viewmat, K, W, H = model._camera_matrices(cam, cam.camera_to_worlds)
    scales = torch.exp(model.scales)
    visible = visible_gaussians(model.means, model.quats, scales, viewmat, K, W, H, backend="reference")
    assert visible[:100].all() and not visible[120:].any()
    colors = torch.rand(model.means.shape[0], 4, requires_grad=True)
    from ilov3splat_ns.kernels.backend import rasterize

    render, _, info = rasterize(model.means, model.quats, scales, torch.sigmoid(model.opacities).squeeze(-1), colors,
                                viewmat, K, W, H, backend="reference")  # fmt: skip
    assert torch.equal(info["radii"][0] > 0, visible)
    render.sum().backward()
    assert colors.grad[~visible].abs().max() == 0


@pytest.mark.parametrize("contract", [False, True])
def test_recompute_gives_the_same_codes_and_gradients(contract):
    results = []
    for recompute in (False, True):
        config = dataclasses.replace(small_language_field(recompute), contract=contract)
        torch.manual_seed(0)
        field = LanguageField(config)
        with torch.no_grad():
            field.encoding.grids[0].params.uniform_(-1, 1)
        means = (torch.rand(50, 3, generator=torch.Generator().manual_seed(1)) * 3 - 1.5).requires_grad_(True)
        codes = field(means, torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
        g = torch.randn(codes.shape, generator=torch.Generator().manual_seed(2))
        results.append((codes, *torch.autograd.grad(codes, [means, *field.parameters()], g)))
    assert results[0][1].abs().max() > 0
    for got, expected in zip(results[1], results[0]):
        torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_the_scene_box_is_checked_and_moved_once_per_box():
    field = LanguageField(small_language_field())
    means = torch.rand(20, 3) * 2 - 1
    box = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    first = field(means, box)
    cached = field._aabb_cache[1]
    torch.testing.assert_close(field(means, box.clone()), first, rtol=0, atol=0)
    assert field._aabb_cache[1] is cached  # same values: no new copy
    box2 = torch.tensor([[-2.0, -1, -1], [1, 1, 1]])
    assert not torch.equal(field(means, box2), first)
    assert field._aabb_cache[1] is not cached
    with pytest.raises(Exception, match="aabb max must exceed min"):
        field(means, torch.tensor([[1.0, -1, -1], [1, 1, 1]]))
