"""The semantic channels rendered on a pixel lattice (every s-th pixel) equal the full render at those pixels, in
values and in the gradients of a loss there (reference rasterizer on the CPU; gsplat in the GPU group), and the
model's lattice path equals its fused full-resolution path at the lattice pixels."""

from __future__ import annotations

import math

import pytest
import torch
from joint_models import small_joint_model
from nerfstudio.cameras.cameras import Cameras, CameraType

from ilov3splat_ns.kernels.backend import rasterize
from ilov3splat_ns.kernels.lattice import LatticeError, PixelLattice, auto_stride, random_lattice

CUDA = pytest.param(
    "cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]
)


def test_lattice_geometry():
    lattice = PixelLattice(stride=3, offset_y=2, offset_x=1, height=10, width=11)
    assert (lattice.lattice_height, lattice.lattice_width) == (3, 4)  # rows 2, 5, 8; cols 1, 4, 7, 10
    rows, cols = lattice.image_pixels(torch.tensor([0, 2]), torch.tensor([0, 3]))
    assert rows.tolist() == [2, 8] and cols.tolist() == [1, 10]
    for height, width, pixels in [(400, 400, 4096), (750, 1000, 4096), (84, 112, 2048), (30, 40, 200), (7, 10, 50)]:
        s = auto_stride(height, width, pixels, min_pixels=0)
        assert (height // s) * (width // s) >= pixels or s == 1
        assert ((height // (s + 1)) * (width // (s + 1)) < pixels) or s == 1
        for offset_y in range(s):
            for offset_x in range(s):
                grid = PixelLattice(s, offset_y, offset_x, height, width)
                assert grid.lattice_height * grid.lattice_width >= min(pixels, height * width)
    assert auto_stride(400, 400, 4096, min_pixels=0) == 6 and auto_stride(84, 112, 2048, min_pixels=0) == 2
    assert auto_stride(30, 40, 4096) == 1 and auto_stride(84, 112, 2048) == 1  # the 16384-pixel floor
    assert auto_stride(400, 400, 4096) == 3 and auto_stride(750, 1000, 4096) == 6
    generator = torch.Generator().manual_seed(0)
    offsets = {random_lattice(20, 20, 4, generator)[1:3] for _ in range(200)}
    assert offsets == {(y, x) for y in range(4) for x in range(4)}
    with pytest.raises(LatticeError):
        random_lattice(5, 8, 6)


def _gaussians(device: str, n: int = 300, seed: int = 0, max_opacity: float = 0.34):
    g = torch.Generator().manual_seed(seed)
    params = {
        "means": torch.cat([(torch.rand(n, 2, generator=g) - 0.5) * 1.6, (torch.rand(n, 1, generator=g) - 0.5)], 1),
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        "scales": torch.exp(math.log(0.03) + 0.6 * torch.randn(n, 3, generator=g)),
        "opacities": max_opacity * torch.rand(n, generator=g),
        "colors": torch.randn(n, 7, generator=g),
    }
    return {k: v.to(device).requires_grad_(True) for k, v in params.items()}


def _camera(device: str, width: int, height: int):
    viewmat = torch.eye(4, device=device)
    viewmat[2, 3] = 2.5
    K = torch.tensor([[0.9 * width, 0, width / 2 + 0.3], [0, 0.9 * width, height / 2 - 0.2], [0, 0, 1]], device=device)
    return viewmat[None], K[None]


def _render_and_grads(p, viewmat, K, width, height, eps2d, mode, color_weights, alpha_weights, tile_size=16):
    """Render, alpha, and the gradients of sum(color_weights · render) + sum(alpha_weights · alpha)."""
    render, alpha, _ = rasterize(p["means"], p["quats"], p["scales"], p["opacities"], p["colors"], viewmat, K, width,
                                 height, eps2d=eps2d, packed=False, rasterize_mode=mode, tile_size=tile_size,
                                 backend="auto")  # fmt: skip
    render, alpha = render[0], alpha[0]
    loss = (color_weights * render).sum() + (alpha_weights * alpha).sum()
    grads = torch.autograd.grad(loss, list(p.values()))
    return render.detach(), alpha.detach(), dict(zip(p, grads))


@pytest.mark.parametrize("device", ["cpu", CUDA])
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
@pytest.mark.parametrize("stride,offset_y,offset_x,tile_size", [(2, 0, 1, 16), (3, 2, 0, 8), (5, 4, 3, 8)])
def test_lattice_render_equals_the_full_render_at_its_pixels(device, mode, stride, offset_y, offset_x, tile_size):
    width, height = 53, 41  # not multiples of the strides
    p = _gaussians(device)
    viewmat, K = _camera(device, width, height)
    lattice = PixelLattice(stride, offset_y, offset_x, height, width)
    h_l, w_l = lattice.lattice_height, lattice.lattice_width
    ii, jj = torch.meshgrid(torch.arange(h_l), torch.arange(w_l), indexing="ij")
    rows, cols = (t.to(device) for t in lattice.image_pixels(ii, jj))
    g = torch.Generator().manual_seed(5)
    color_weights = torch.randn(h_l, w_l, 7, generator=g).to(device)  # a loss that reads only the lattice pixels
    alpha_weights = torch.randn(h_l, w_l, 1, generator=g).to(device)
    full_color_weights = torch.zeros(height, width, 7, device=device)
    full_color_weights[rows, cols] = color_weights
    full_alpha_weights = torch.zeros(height, width, 1, device=device)
    full_alpha_weights[rows, cols] = alpha_weights

    full, full_alpha, full_grads = _render_and_grads(
        p, viewmat, K, width, height, 0.3, mode, full_color_weights, full_alpha_weights
    )  # fmt: skip
    sub, sub_alpha, sub_grads = _render_and_grads(
        p, viewmat, lattice.intrinsics(K), w_l, h_l, lattice.eps2d(0.3), mode, color_weights, alpha_weights, tile_size
    )  # fmt: skip
    tol = dict(rtol=1e-5, atol=1e-6) if device == "cpu" else dict(rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(sub, full[rows, cols], **tol)
    torch.testing.assert_close(sub_alpha, full_alpha[rows, cols], **tol)
    assert full_alpha[rows, cols].max() > 0.3  # something is rendered there
    for name, grad in full_grads.items():
        scale = grad.abs().max()
        assert scale > 0, name
        atol = 1e-5 if device == "cpu" else 1e-4
        torch.testing.assert_close(sub_grads[name] / scale, grad / scale, rtol=0, atol=atol, msg=name)


def test_opaque_gaussians_differ_only_in_far_tails():
    # With opacities up to 1 the lattice can keep contributions beyond 3 sigma that the full render's tiles cut:
    # small differences at some pixels, none large.
    width, height = 53, 41
    p = _gaussians("cpu", max_opacity=1.0)
    viewmat, K = _camera("cpu", width, height)
    lattice = PixelLattice(4, 1, 2, height, width)
    with torch.no_grad():
        full = rasterize(p["means"], p["quats"], p["scales"], p["opacities"], p["colors"], viewmat, K, width, height,
                         packed=False, backend="reference")[0][0]  # fmt: skip
        sub = rasterize(p["means"], p["quats"], p["scales"], p["opacities"], p["colors"], viewmat,
                        lattice.intrinsics(K), lattice.lattice_width, lattice.lattice_height, eps2d=lattice.eps2d(),
                        packed=False, backend="reference")[0][0]  # fmt: skip
    ii, jj = torch.meshgrid(torch.arange(lattice.lattice_height), torch.arange(lattice.lattice_width), indexing="ij")
    rows, cols = lattice.image_pixels(ii, jj)
    diff = (sub - full[rows, cols]).abs()
    assert diff.max() < 0.05 * full.abs().max()


# ---------------------------------------------------------------------------------------------------------------
# The model's lattice path


def make_model(device: str, stride: int):
    return small_joint_model(device, stride, perturb=True)


def _model_camera(width: int = 43, height: int = 33) -> Cameras:
    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0]])[None]
    return Cameras(camera_to_worlds=c2w, fx=42.0, fy=42.0, cx=width / 2, cy=height / 2, width=width, height=height,
                   camera_type=CameraType.PERSPECTIVE)  # fmt: skip


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_model_lattice_path_equals_the_fused_render(device, monkeypatch):
    fixed = PixelLattice(3, 1, 2, 33, 43)
    monkeypatch.setattr("ilov3splat_ns.ilov3splat_model.random_lattice", lambda h, w, s: fixed)
    results = []
    for stride in (1, 3):
        model = make_model(device, stride)
        out = model.get_outputs(_model_camera().to(device))
        features = out["semantic_features"]
        if stride == 1:
            ii, jj = torch.meshgrid(
                torch.arange(fixed.lattice_height), torch.arange(fixed.lattice_width), indexing="ij"
            )
            rows, cols = fixed.image_pixels(ii, jj)
            features = features[rows.to(device), cols.to(device)]
        else:
            assert out["semantic_lattice"] == fixed
        assert features.shape == (fixed.lattice_height, fixed.lattice_width, model.semantic_heads.feature_dim)
        weights = torch.randn(features.shape, generator=torch.Generator().manual_seed(3)).to(device)
        params = {name: p for name, p in model.named_parameters() if p.requires_grad}
        grads = torch.autograd.grad((weights * features).sum(), list(params.values()), allow_unused=True)
        results.append((features.detach(), out["rgb"].detach(), dict(zip(params, grads))))
    (fused, fused_rgb, fused_grads), (sub, sub_rgb, sub_grads) = results
    tol = dict(rtol=1e-5, atol=1e-6) if device == "cpu" else dict(rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(sub, fused, **tol)
    torch.testing.assert_close(sub_rgb, fused_rgb, **tol)  # the RGB render is splatfacto's in both
    assert fused.abs().max() > 0.01
    for name, grad in fused_grads.items():
        if grad is None or sub_grads[name] is None:  # colours: in the fused render, but no part of this loss
            assert all(g is None or g.abs().max() == 0 for g in (grad, sub_grads[name])), name
            continue
        atol = 1e-4 * float(grad.abs().max()) + 1e-7
        torch.testing.assert_close(sub_grads[name].to(device), grad, rtol=1e-4, atol=atol, msg=name)
