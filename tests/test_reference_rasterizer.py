"""The pure-PyTorch reference rasterizer against closed forms, gsplat's own pure-torch code and gsplat CUDA."""

from __future__ import annotations

import math

import pytest
import torch

import ilov3splat_ns.kernels.reference_rasterizer as rr
from ilov3splat_ns.kernels.backend import RasterizerBackendError, rasterize, resolve_backend
from ilov3splat_ns.kernels.reference_rasterizer import (
    RasterizationInputError,
    reference_rasterization,
    reference_rasterize_to_pixels,
    spherical_harmonics,
)

# ---------------------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------------------


def _camera(cx: float, cy: float, focal: float = 100.0, dtype=torch.float32):
    viewmats = torch.eye(4, dtype=dtype)[None]
    Ks = torch.tensor([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]], dtype=dtype)[None]
    return viewmats, Ks


def _on_axis(sigmas2d_sq, depths, focal=100.0, eps2d=0.3, dtype=torch.float32):
    """Gaussians on the optical axis at `depths` whose blurred 2D variances along x / y are `sigmas2d_sq`.

    On the axis the projection Jacobian is diag(f/z, f/z), so the 2D covariance is diag((f s/z)^2) + eps2d.
    """
    n = len(depths)
    z = torch.tensor(depths, dtype=torch.float64)
    var = torch.tensor(sigmas2d_sq, dtype=torch.float64).reshape(n, 2)
    scales = torch.ones(n, 3, dtype=torch.float64) * 0.01
    scales[:, :2] = torch.sqrt(var - eps2d) * z[:, None] / focal
    means = torch.zeros(n, 3, dtype=torch.float64)
    means[:, 2] = z
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n, dtype=torch.float64)
    return means.to(dtype), quats.to(dtype), scales.to(dtype)


def _random_scene(n, width, height, n_cams=1, seed=0, dtype=torch.float32, device="cpu", max_radius=8.0):
    g = torch.Generator().manual_seed(seed)
    focal = 0.8 * width
    z = 2.0 + 3.0 * torch.rand(n, generator=g, dtype=torch.float64)
    means = torch.stack(
        [
            (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 1.3 * width / focal * z,
            (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 1.3 * height / focal * z,
            z,
        ],
        dim=-1,
    )
    radius_px = 1.5 + (max_radius - 1.5) * torch.rand(n, generator=g, dtype=torch.float64)
    scales = (radius_px / 3 * z / focal)[:, None] * (0.5 + torch.rand(n, 3, generator=g, dtype=torch.float64))
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opacities = 0.1 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    viewmats = torch.eye(4, dtype=torch.float64).repeat(n_cams, 1, 1)
    for c in range(1, n_cams):  # small rotation about y plus a shift
        a = 0.1 * c
        viewmats[c, :3, :3] = torch.tensor(
            [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64
        )
        viewmats[c, :3, 3] = torch.tensor([0.1 * c, -0.05 * c, 0.2 * c], dtype=torch.float64)
    Ks = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=torch.float64)
    Ks = Ks.repeat(n_cams, 1, 1)
    out = [t.to(dtype=dtype, device=device) for t in (means, quats, scales, opacities, colors, viewmats, Ks)]
    return out


def gsplat_kernel_port(
    means2d,
    conics,
    colors,
    opacities,
    radii,
    depths,
    width,
    height,
    tile_size=16,
    backgrounds=None,
    per_pixel_means2d=None,
):
    """Line-by-line port of gsplat 1.4.0's rasterize_to_pixels_fwd.cu over gsplat's own pure-torch tile lists.

    Autograd-differentiable. With `per_pixel_means2d` [C, H*W, N, 2] every pixel reads its own copy of the
    means, so the gradient with respect to it is the per-pixel dL/dmeans2d (absgrad's summand).
    """
    from gsplat.cuda._torch_impl import _isect_offset_encode, _isect_tiles

    C, N, D = colors.shape
    tile_w, tile_h = math.ceil(width / tile_size), math.ceil(height / tile_size)
    _, isect_ids, flatten_ids = _isect_tiles(means2d.detach(), radii, depths.detach(), tile_size, tile_w, tile_h)
    offsets = _isect_offset_encode(isect_ids, C, tile_w, tile_h).flatten().tolist() + [len(flatten_ids)]
    flatten_ids = flatten_ids.tolist()
    dtype = means2d.dtype
    index, out_colors, out_alphas = [], [], []
    for c in range(C):
        for ty in range(tile_h):
            for tx in range(tile_w):
                tile = (c * tile_h + ty) * tile_w + tx
                ys, xs = torch.meshgrid(
                    torch.arange(ty * tile_size, min((ty + 1) * tile_size, height)),
                    torch.arange(tx * tile_size, min((tx + 1) * tile_size, width)),
                    indexing="ij",
                )
                ys, xs = ys.flatten(), xs.flatten()
                px, py = xs.to(dtype) + 0.5, ys.to(dtype) + 0.5
                T = torch.ones(len(xs), dtype=dtype)
                acc = torch.zeros(len(xs), D, dtype=dtype)
                done = torch.zeros(len(xs), dtype=torch.bool)
                for idx in range(offsets[tile], offsets[tile + 1]):
                    cam, gid = divmod(flatten_ids[idx], N)
                    assert cam == c
                    if per_pixel_means2d is None:
                        xy = means2d[cam, gid][None]
                    else:
                        xy = per_pixel_means2d[cam, ys * width + xs, gid]
                    con, opac = conics[cam, gid], opacities[cam, gid]
                    dx, dy = xy[:, 0] - px, xy[:, 1] - py
                    sigma = 0.5 * (con[0] * dx * dx + con[2] * dy * dy) + con[1] * dx * dy
                    alpha = torch.clamp(opac * torch.exp(-sigma), max=0.999)
                    skip = (sigma < 0) | (alpha < 1.0 / 255.0) | done
                    next_T = T * (1.0 - alpha)
                    stop = ~skip & (next_T <= 1e-4)
                    done = done | stop
                    use = ~skip & ~stop
                    acc = acc + torch.where(use, alpha * T, torch.zeros_like(T))[:, None] * colors[cam, gid]
                    T = torch.where(use, next_T, T)
                if backgrounds is not None:
                    acc = acc + T[:, None] * backgrounds[c]
                index.append(c * height * width + ys * width + xs)
                out_colors.append(acc)
                out_alphas.append(1.0 - T)
    index = torch.cat(index)
    render_colors = torch.zeros(C * height * width, D, dtype=dtype).index_put((index,), torch.cat(out_colors))
    render_alphas = torch.zeros(C * height * width, dtype=dtype).index_put((index,), torch.cat(out_alphas))
    return render_colors.reshape(C, height, width, D), render_alphas.reshape(C, height, width, 1)


@pytest.fixture
def small_steps(monkeypatch):
    """Force several compositing steps and chunks per step even for tiny scenes."""
    monkeypatch.setattr(rr, "CANDIDATES_PER_STEP", 2)
    monkeypatch.setattr(rr, "MAX_PAIRS_PER_CHUNK", 2 * 64 * 2)


# ---------------------------------------------------------------------------------------------------------------
# closed forms
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("opacity", [0.8, 1.0])
def test_single_gaussian_centre_and_one_sigma(opacity):
    # blurred variances 4 (x) and 9 (y): pixel (12, 10) is 1 sigma along x, (10, 13) 1 sigma along y
    viewmats, Ks = _camera(10.5, 10.5)
    means, quats, scales = _on_axis([4.0, 9.0], [5.0])
    color = torch.tensor([[0.2, 0.5, 0.9]])
    rgb, alpha, meta = reference_rasterization(
        means, quats, scales, torch.tensor([opacity]), color, viewmats, Ks, 24, 24
    )
    a0 = min(0.999, opacity)
    assert alpha[0, 10, 10, 0].item() == pytest.approx(a0, abs=1e-6)
    assert rgb[0, 10, 10] == pytest.approx((color[0] * a0).tolist(), abs=1e-6)
    one_sigma = opacity * math.exp(-0.5)
    assert alpha[0, 10, 12, 0].item() == pytest.approx(one_sigma, abs=1e-6)
    assert alpha[0, 13, 10, 0].item() == pytest.approx(one_sigma, abs=1e-6)
    assert alpha[0, 13, 12, 0].item() == pytest.approx(opacity * math.exp(-1.0), abs=1e-6)
    assert rgb[0, 10, 12] == pytest.approx((color[0] * one_sigma).tolist(), abs=1e-6)
    assert meta["means2d"][0, 0].tolist() == pytest.approx([10.5, 10.5], abs=1e-5)
    assert meta["conics"][0, 0].tolist() == pytest.approx([0.25, 0.0, 1 / 9], abs=1e-6)  # inverse of diag(4, 9)
    assert meta["depths"][0, 0].item() == pytest.approx(5.0)


def test_antialiased_compensation():
    viewmats, Ks = _camera(10.5, 10.5)
    means, quats, scales = _on_axis([4.0, 9.0], [5.0])
    _, alpha, meta = reference_rasterization(
        means, quats, scales, torch.tensor([0.8]), torch.ones(1, 3), viewmats, Ks, 24, 24, rasterize_mode="antialiased"
    )
    compensation = math.sqrt((3.7 * 8.7) / (4.0 * 9.0))  # sqrt(det(cov2d) / det(cov2d + eps2d I))
    assert alpha[0, 10, 10, 0].item() == pytest.approx(0.8 * compensation, abs=1e-6)
    assert alpha[0, 10, 12, 0].item() == pytest.approx(0.8 * compensation * math.exp(-0.5), abs=1e-6)
    assert meta["opacities"][0, 0].item() == pytest.approx(0.8 * compensation, abs=1e-6)


@pytest.mark.parametrize("reverse", [False, True])
def test_two_gaussians_front_to_back(reverse):
    viewmats, Ks = _camera(8.5, 8.5)
    means, quats, scales = _on_axis([[3.0, 3.0], [6.0, 6.0]], [4.0, 6.0])
    opacities = torch.tensor([0.6, 0.7])
    colors = torch.tensor([[1.0, 0.0, 0.2], [0.0, 1.0, 0.4]])
    order = [1, 0] if reverse else [0, 1]
    rgb, alpha, _ = reference_rasterization(
        means[order], quats[order], scales[order], opacities[order], colors[order], viewmats, Ks, 16, 16
    )
    a1, a2 = 0.6, 0.7  # at the common centre alpha = opacity; the nearer one (z=4) is composited first
    expected = colors[0] * a1 + colors[1] * a2 * (1 - a1)
    assert rgb[0, 8, 8].tolist() == pytest.approx(expected.tolist(), abs=1e-6)
    assert alpha[0, 8, 8, 0].item() == pytest.approx(1 - (1 - a1) * (1 - a2), abs=1e-6)


def test_background_compositing():
    viewmats, Ks = _camera(8.5, 8.5)
    means, quats, scales = _on_axis([[3.0, 3.0]], [4.0])
    colors = torch.tensor([[1.0, 0.5, 0.0]])
    bg = torch.tensor([[0.1, 0.2, 0.3]])
    rgb, alpha, _ = reference_rasterization(means, quats, scales, torch.tensor([0.6]), colors, viewmats, Ks, 40, 16)
    rgb_bg, alpha_bg, _ = reference_rasterization(
        means, quats, scales, torch.tensor([0.6]), colors, viewmats, Ks, 40, 16, backgrounds=bg
    )
    torch.testing.assert_close(alpha_bg, alpha)
    torch.testing.assert_close(rgb_bg, rgb + (1 - alpha) * bg[:, None, None, :])
    assert rgb_bg[0, 8, 8].tolist() == pytest.approx((colors[0] * 0.6 + 0.4 * bg[0]).tolist(), abs=1e-6)
    assert rgb_bg[0, 8, 39].tolist() == pytest.approx(bg[0].tolist())  # not reached by the Gaussian
    assert alpha_bg[0, 8, 39, 0].item() == 0.0


def test_transmittance_stop_rule_excludes_the_crossing_gaussian_and_all_behind():
    viewmats, Ks = _camera(8.5, 8.5)
    depths = [2.0, 3.0, 4.0, 5.0, 6.0]
    means, quats, scales = _on_axis([[3.0, 3.0]] * 5, depths)
    # T after each: 0.05, 2.5e-3, 1.25e-4 (> 1e-4, kept), then 1.25e-5 (<= 1e-4: stop, excluded); the last one
    # (alpha 0.1) would leave T = 1.125e-4 > 1e-4 if it were looked at, but the pixel is finished
    opacities = torch.tensor([0.95, 0.95, 0.95, 0.9, 0.1])
    colors = torch.rand(5, 3, generator=torch.Generator().manual_seed(0))
    rgb, alpha, _ = reference_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16)
    T, expected = 1.0, torch.zeros(3)
    for k in range(3):
        expected += colors[k] * 0.95 * T
        T *= 0.05
    assert alpha[0, 8, 8, 0].item() == pytest.approx(1 - 0.05**3, abs=1e-6)
    assert rgb[0, 8, 8].tolist() == pytest.approx(expected.tolist(), abs=1e-6)
    colors_changed = colors.clone()
    colors_changed[3:] = 7.0
    rgb2, _, _ = reference_rasterization(means, quats, scales, opacities, colors_changed, viewmats, Ks, 16, 16)
    assert rgb2[0, 8, 8].tolist() == pytest.approx(rgb[0, 8, 8].tolist(), abs=1e-6)


@pytest.mark.parametrize("opacity, reached", [(0.08, False), (0.1, True)])
def test_alpha_below_1_over_255_is_skipped(opacity, reached):
    # variance 4: at 5 px alpha = o exp(-25/8); 0.08 * 0.0439 = 0.00351 < 1/255 <= 0.1 * 0.0439 = 0.00439
    viewmats, Ks = _camera(10.5, 10.5)
    means, quats, scales = _on_axis([[4.0, 4.0]], [5.0])
    _, alpha, meta = reference_rasterization(
        means, quats, scales, torch.tensor([opacity]), torch.ones(1, 3), viewmats, Ks, 24, 24
    )
    assert meta["radii"][0, 0].item() == 7  # ceil(3 sqrt(4 + 0.1)): the pixel is inside the radius
    value = opacity * math.exp(-25.0 / 8.0)
    assert alpha[0, 10, 15, 0].item() == pytest.approx(value if reached else 0.0, abs=1e-7)


def test_tile_rule_matches_gsplat():
    # radius 9 around x = 23: gsplat lists the Gaussian for tiles floor(14/16)=0 .. ceil(32/16)=2 (exclusive), so
    # pixel 13 (9.5 px left, tile 0) gets alpha while pixel 32 (9.5 px right, tile 2) gets none
    var = (8.99 / 3.0) ** 2 - 0.1
    viewmats, Ks = _camera(23.0, 8.5)
    means, quats, scales = _on_axis([[var, var]], [5.0])
    _, alpha, meta = reference_rasterization(
        means, quats, scales, torch.tensor([0.9]), torch.ones(1, 3), viewmats, Ks, 48, 16
    )
    assert meta["radii"][0, 0].item() == 9
    value = 0.9 * math.exp(-0.5 * 9.5**2 / var)
    assert value > 1 / 255
    assert alpha[0, 8, 13, 0].item() == pytest.approx(value, rel=1e-5)
    assert alpha[0, 8, 32, 0].item() == 0.0


def test_depth_modes():
    viewmats, Ks = _camera(8.5, 8.5)
    means, quats, scales = _on_axis([[3.0, 3.0], [6.0, 6.0]], [4.0, 6.0])
    opacities = torch.tensor([0.5, 0.6])
    colors = torch.tensor([[1.0, 0.0, 0.2], [0.0, 1.0, 0.4]])
    bg = torch.tensor([[0.3, 0.3, 0.3]])
    args = (means, quats, scales, opacities, colors, viewmats, Ks, 16, 16)
    rgb, alpha, _ = reference_rasterization(*args, backgrounds=bg)
    depth_sum, depth_alpha = 0.5 * 4.0 + 0.6 * 0.5 * 6.0, 0.8  # sum w z and sum w at the centre
    d, _, _ = reference_rasterization(*args, render_mode="D", backgrounds=bg)  # backgrounds ignored for depth
    ed, _, _ = reference_rasterization(*args, render_mode="ED")
    rgbd, alpha_d, _ = reference_rasterization(*args, render_mode="RGB+D", backgrounds=bg)
    rgbed, _, _ = reference_rasterization(*args, render_mode="RGB+ED", backgrounds=bg)
    assert d.shape[-1] == 1 and ed.shape[-1] == 1 and rgbd.shape[-1] == 4 and rgbed.shape[-1] == 4
    assert d[0, 8, 8, 0].item() == pytest.approx(depth_sum, abs=1e-5)
    assert ed[0, 8, 8, 0].item() == pytest.approx(depth_sum / depth_alpha, abs=1e-5)
    torch.testing.assert_close(rgbd[..., :3], rgb)
    torch.testing.assert_close(rgbed[..., :3], rgb)
    torch.testing.assert_close(rgbd[..., 3:], d)
    torch.testing.assert_close(rgbed[..., 3:], ed)
    torch.testing.assert_close(alpha_d, alpha)
    # ED divides by alpha clamped at 1e-10: empty pixels stay 0
    assert ed[0, 0, 0, 0].item() == 0.0


# ---------------------------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------------------------


def test_gradcheck_float64(small_steps):
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(
        5, 20, 14, seed=3, dtype=torch.float64, max_radius=6
    )
    opacities = 0.3 + 0.3 * torch.rand(5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    bg = torch.tensor([[0.2, 0.4, 0.1]], dtype=torch.float64)

    def render(means, quats, scales, opacities, colors):
        rgb, alpha, _ = reference_rasterization(
            means, quats, scales, opacities, colors, viewmats, Ks, 20, 14, backgrounds=bg, render_mode="RGB+ED"
        )
        return rgb, alpha

    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    with torch.no_grad():
        _, alpha = render(*inputs)
    assert alpha.max() > 0.3  # the Gaussians are really in view
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_gradcheck_full_jacobian_tiny(monkeypatch):
    # every output against every input (no random projection), one candidate per step, one tile per chunk
    monkeypatch.setattr(rr, "CANDIDATES_PER_STEP", 1)
    monkeypatch.setattr(rr, "MAX_PAIRS_PER_CHUNK", 64)
    means, quats, scales, _, colors, viewmats, Ks = _random_scene(3, 10, 8, seed=3, dtype=torch.float64, max_radius=5)
    opacities = torch.tensor([0.4, 0.5, 0.6], dtype=torch.float64)
    bg = torch.tensor([[0.2, 0.4, 0.1]], dtype=torch.float64)

    def render(means, quats, scales, opacities, colors):
        rgb, alpha, _ = reference_rasterization(
            means, quats, scales, opacities, colors, viewmats, Ks, 10, 8, backgrounds=bg, render_mode="RGB+D"
        )
        return rgb, alpha

    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_sh_and_antialiased(small_steps):
    means, quats, scales, _, _, viewmats, Ks = _random_scene(4, 16, 12, seed=5, dtype=torch.float64, max_radius=6)
    opacities = torch.tensor([0.4, 0.5, 0.3, 0.45], dtype=torch.float64)
    sh = 0.3 * torch.randn(4, 9, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

    def render(means, scales, opacities, sh):
        rgb, alpha, _ = reference_rasterization(
            means, quats, scales, opacities, sh, viewmats, Ks, 16, 12, sh_degree=2, rasterize_mode="antialiased"
        )
        return rgb, alpha

    inputs = [t.clone().requires_grad_(True) for t in (means, scales, opacities, sh)]
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_gradcheck_rasterize_stage_with_backgrounds(small_steps):
    # the compositing Function alone, with per-camera colours [C, N, D] and a differentiable background
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(
        6, 20, 14, n_cams=2, seed=4, dtype=torch.float64, max_radius=6
    )
    opacities = torch.full((6,), 0.5, dtype=torch.float64)
    _, _, meta = reference_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 20, 14)
    radii, depths = meta["radii"], meta["depths"].detach()
    g = torch.Generator().manual_seed(0)
    inputs = [
        meta["means2d"].detach().clone().requires_grad_(True),
        meta["conics"].detach().clone().requires_grad_(True),
        torch.rand(2, 6, 4, generator=g, dtype=torch.float64).requires_grad_(True),
        meta["opacities"].detach().clone().requires_grad_(True),
        torch.rand(2, 4, generator=g, dtype=torch.float64).requires_grad_(True),
    ]

    def stage(m2d, con, col, opa, bg):
        rgb, alpha, _ = reference_rasterize_to_pixels(m2d, con, col, opa, radii, depths, 20, 14, backgrounds=bg)
        return rgb, alpha

    assert torch.autograd.gradcheck(stage, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_culled_gaussians_give_finite_zero_gradients():
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(6, 20, 14, seed=3)
    means[0, 2] = -1.0  # behind the camera
    means[1, 2] = 0.0  # on the camera plane
    means[2, 0] = 100.0  # far off-image
    scales[3] = 0.0  # degenerate: det = eps2d^2 > 0, still drawn
    params = [t.requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    rgb, alpha, meta = reference_rasterization(*params, viewmats, Ks, 20, 14, rasterize_mode="antialiased")
    (rgb.sum() + alpha.sum()).backward()
    assert meta["radii"][0, :3].tolist() == [0, 0, 0]
    for p in params:
        assert torch.isfinite(p.grad).all()
    assert means.grad[:3].abs().max().item() == 0.0


@pytest.mark.parametrize("budget", [0, 3 * 64 * 2])
def test_backward_from_kept_steps_equals_recomputed(small_steps, monkeypatch, budget):
    # The backward reads the forward's step values for the first BACKWARD_CACHE_PAIRS pairs and recomputes the rest:
    # every output and gradient bitwise the same as all kept (the default budget here), with none or some kept.
    def render():
        means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(40, 32, 24, n_cams=2, seed=5)
        params = [t.requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
        backgrounds = torch.tensor([[0.1, 0.2, 0.3], [0.3, 0.2, 0.1]])
        rgb, alpha, meta = reference_rasterization(*params, viewmats, Ks, 32, 24, absgrad=True, backgrounds=backgrounds)
        weights = torch.rand(rgb.shape, generator=torch.Generator().manual_seed(1))
        ((rgb * weights).sum() + alpha.square().sum()).backward()
        return [rgb, alpha, meta["means2d"].absgrad, *(p.grad for p in params)]

    kept = render()
    monkeypatch.setattr(rr, "BACKWARD_CACHE_PAIRS", budget)
    for a, b in zip(kept, render()):
        assert torch.equal(a, b)


# ---------------------------------------------------------------------------------------------------------------
# channels and SH
# ---------------------------------------------------------------------------------------------------------------


def test_result_independent_of_channel_count():
    means, quats, scales, opacities, _, viewmats, Ks = _random_scene(80, 40, 30, seed=1)
    features = torch.rand(80, 97, generator=torch.Generator().manual_seed(3))
    wide, alpha_wide, _ = reference_rasterization(means, quats, scales, opacities, features, viewmats, Ks, 40, 30)
    assert wide.shape == (1, 30, 40, 97)
    for d in (1, 3, 8, 32):
        narrow, alpha, _ = reference_rasterization(
            means, quats, scales, opacities, features[:, :d], viewmats, Ks, 40, 30
        )
        torch.testing.assert_close(narrow, wide[..., :d], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(alpha, alpha_wide)
    for k in (0, 50, 96):
        one, _, _ = reference_rasterization(
            means, quats, scales, opacities, features[:, k : k + 1], viewmats, Ks, 40, 30
        )
        torch.testing.assert_close(one[..., 0], wide[..., k], atol=1e-6, rtol=1e-6)
    assert wide.abs().max() > 0.1


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_spherical_harmonics_equals_gsplat(degree):
    from gsplat.cuda._torch_impl import _spherical_harmonics

    g = torch.Generator().manual_seed(degree)
    dirs = torch.randn(50, 3, generator=g, dtype=torch.float64) * 3
    coeffs = torch.randn(50, 25, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(spherical_harmonics(degree, dirs, coeffs), _spherical_harmonics(degree, dirs, coeffs))


def test_sh_rendering_equals_gsplat_sh_colours():
    from gsplat.cuda._torch_impl import _spherical_harmonics

    means, quats, scales, opacities, _, viewmats, Ks = _random_scene(60, 32, 24, n_cams=2, seed=2)
    sh = 0.4 * torch.randn(60, 16, 3, generator=torch.Generator().manual_seed(7))
    rgb, alpha, _ = reference_rasterization(means, quats, scales, opacities, sh, viewmats, Ks, 32, 24, sh_degree=3)
    campos = torch.linalg.inv(viewmats)[:, :3, 3]
    colors = torch.clamp_min(_spherical_harmonics(3, means[None] - campos[:, None], sh.expand(2, -1, -1, -1)) + 0.5, 0)
    rgb_plain, alpha_plain, _ = reference_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 32, 24)
    torch.testing.assert_close(rgb, rgb_plain, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(alpha, alpha_plain)
    assert (colors[0] - colors[1]).abs().max() > 1e-3  # really view dependent


# ---------------------------------------------------------------------------------------------------------------
# against gsplat's own pure-torch implementation
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_projection_equals_gsplat_torch_impl(dtype, tol, rasterize_mode):
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(200, 40, 30, n_cams=3, seed=11, dtype=dtype)
    means[:5, 2] = -1.0  # culled by depth
    _, _, meta = reference_rasterization(
        means, quats, scales, opacities, colors, viewmats, Ks, 40, 30, rasterize_mode=rasterize_mode
    )
    covars, _ = _quat_scale_to_covar_preci(quats, scales, True, False, triu=False)
    radii, means2d, depths, conics, comp = _fully_fused_projection(
        means, covars, viewmats, Ks, 40, 30, calc_compensations=(rasterize_mode == "antialiased")
    )
    assert torch.equal(meta["radii"], radii)
    keep = radii > 0
    assert 0 < keep.sum() < keep.numel()  # some culled off-image or by depth, most kept
    torch.testing.assert_close(meta["means2d"][keep], means2d[keep], atol=tol * 100, rtol=tol)
    torch.testing.assert_close(meta["depths"][keep], depths[keep], atol=tol, rtol=tol)
    torch.testing.assert_close(meta["conics"][keep], conics[keep], atol=tol, rtol=tol * 10)
    expected_opacities = opacities.repeat(3, 1) * (comp if comp is not None else 1.0)
    torch.testing.assert_close(meta["opacities"][keep], expected_opacities[keep], atol=tol, rtol=tol)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 2e-6)])
@pytest.mark.parametrize("steps", ["default", "small"])
def test_rasterization_equals_gsplat_kernel_port(dtype, tol, steps, request):
    """gsplat's pure-torch projection + gsplat's pure-torch tile intersection + a port of its CUDA forward."""
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    if steps == "small":
        request.getfixturevalue("small_steps")
    width, height = 45, 30  # partial tiles on both axes
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(
        300, width, height, n_cams=2, seed=21, dtype=dtype, max_radius=12
    )
    opacities[:150] = 0.99  # enough overlap that many pixels reach the transmittance stop
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.5, 0.0, 1.0]], dtype=dtype)
    rgb, alpha, _ = reference_rasterization(
        means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds=bg
    )

    covars, _ = _quat_scale_to_covar_preci(quats, scales, True, False, triu=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(means, covars, viewmats, Ks, width, height)
    expected_rgb, expected_alpha = gsplat_kernel_port(
        means2d, conics, colors.expand(2, -1, -1), opacities.repeat(2, 1), radii, depths, width, height, backgrounds=bg
    )
    torch.testing.assert_close(alpha, expected_alpha, atol=tol, rtol=0)
    torch.testing.assert_close(rgb, expected_rgb, atol=tol, rtol=0)
    assert (expected_alpha > 0.999).sum() > 100 and expected_alpha.min() < 0.7


def test_means2d_grad_and_absgrad_equal_brute_force(small_steps):
    dtype = torch.float64
    width, height = 24, 20
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(
        25, width, height, n_cams=2, seed=8, dtype=dtype
    )
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    rgb, alpha, meta = reference_rasterization(*params, viewmats, Ks, width, height, absgrad=True)
    g = torch.Generator().manual_seed(1)
    w_rgb = torch.randn(rgb.shape, generator=g, dtype=dtype)
    w_alpha = torch.randn(alpha.shape, generator=g, dtype=dtype)
    meta["means2d"].retain_grad()
    assert meta["means2d"].grad_fn is not None and meta["means2d"].requires_grad
    ((rgb * w_rgb).sum() + (alpha * w_alpha).sum()).backward()

    m2d = meta["means2d"].detach()
    per_pixel = m2d[:, None].expand(-1, height * width, -1, -1).clone().requires_grad_(True)  # [C, HW, N, 2]
    ref_rgb, ref_alpha = gsplat_kernel_port(
        m2d,
        meta["conics"].detach(),
        colors.expand(2, -1, -1),
        meta["opacities"].detach(),
        meta["radii"],
        meta["depths"].detach(),
        width,
        height,
        per_pixel_means2d=per_pixel,
    )
    torch.testing.assert_close(rgb.detach(), ref_rgb, atol=1e-12, rtol=0)
    ((ref_rgb * w_rgb).sum() + (ref_alpha * w_alpha).sum()).backward()
    grad_per_pixel = per_pixel.grad  # [C, HW, N, 2]
    assert grad_per_pixel.abs().sum() > 0
    torch.testing.assert_close(meta["means2d"].grad, grad_per_pixel.sum(1), atol=1e-10, rtol=1e-8)
    torch.testing.assert_close(meta["means2d"].absgrad, grad_per_pixel.abs().sum(1), atol=1e-10, rtol=1e-8)
    # absgrad differs from |grad| wherever pixels pull a mean in opposite directions
    assert (meta["means2d"].absgrad - meta["means2d"].grad.abs()).max() > 1e-3


def test_means2d_grad_equals_finite_differences():
    dtype = torch.float64
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(10, 20, 16, seed=9, dtype=dtype, max_radius=6)
    opacities = torch.full((10,), 0.4, dtype=dtype)
    rgb, alpha, meta = reference_rasterization(
        means.requires_grad_(True), quats, scales, opacities, colors, viewmats, Ks, 20, 16
    )
    meta["means2d"].retain_grad()
    (rgb.sum() + 2 * alpha.sum()).backward()

    def loss(m2d):
        out, a, _ = reference_rasterize_to_pixels(
            m2d,
            meta["conics"].detach(),
            colors.detach()[None],
            meta["opacities"].detach(),
            meta["radii"],
            meta["depths"].detach(),
            20,
            16,
        )
        return (out.sum() + 2 * a.sum()).item()

    m2d = meta["means2d"].detach()
    visible = torch.nonzero(meta["radii"][0] > 0).flatten()[:4]
    for gid in visible.tolist():
        for axis in range(2):
            step = torch.zeros_like(m2d)
            step[0, gid, axis] = 1e-6
            fd = (loss(m2d + step) - loss(m2d - step)) / 2e-6
            assert meta["means2d"].grad[0, gid, axis].item() == pytest.approx(fd, rel=1e-5, abs=1e-7)


# ---------------------------------------------------------------------------------------------------------------
# inputs, meta, backend switch
# ---------------------------------------------------------------------------------------------------------------


def test_meta_keys_and_shapes():
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(30, 32, 24, n_cams=2, seed=1)
    _, _, meta = reference_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 32, 24)
    assert meta["means2d"].shape == (2, 30, 2) and meta["radii"].shape == (2, 30) and meta["radii"].dtype == torch.int32
    assert meta["depths"].shape == (2, 30) and meta["conics"].shape == (2, 30, 3) and meta["opacities"].shape == (2, 30)
    assert meta["gaussian_ids"] is None and meta["camera_ids"] is None
    assert (meta["width"], meta["height"], meta["n_cameras"], meta["tile_size"]) == (32, 24, 2, 16)
    assert (meta["tile_width"], meta["tile_height"]) == (2, 2)
    assert ((meta["tiles_per_gauss"] > 0) == (meta["radii"] > 0)).all()


def test_bad_inputs_raise_clear_errors():
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(10, 16, 16)
    args = (means, quats, scales, opacities, colors, viewmats, Ks, 16, 16)
    with pytest.raises(RasterizationInputError, match="packed=False"):
        reference_rasterization(*args, packed=True)
    with pytest.raises(ValueError, match="quats must be"):
        reference_rasterization(means, quats[:5], *args[2:])
    with pytest.raises(ValueError, match="render_mode"):
        reference_rasterization(*args, render_mode="RGBD")
    with pytest.raises(ValueError, match="SH coefficients"):
        reference_rasterization(*args, sh_degree=0)
    with pytest.raises(ValueError, match="backgrounds"):
        reference_rasterization(*args, backgrounds=torch.zeros(1, 4))
    # accepted and ignored, as in gsplat for packed=False
    reference_rasterization(*args, sparse_grad=True, channel_chunk=1)


def test_colors_per_camera():
    means, quats, scales, opacities, _, viewmats, Ks = _random_scene(40, 24, 16, n_cams=2, seed=6)
    per_cam = torch.rand(2, 40, 5, generator=torch.Generator().manual_seed(0))
    both, _, _ = reference_rasterization(means, quats, scales, opacities, per_cam, viewmats, Ks, 24, 16)
    for c in range(2):
        one, _, _ = reference_rasterization(
            means, quats, scales, opacities, per_cam[c], viewmats[c : c + 1], Ks[c : c + 1], 24, 16
        )
        torch.testing.assert_close(both[c : c + 1], one)


def test_resolve_backend():
    assert resolve_backend("auto", "cpu") == "reference"
    assert resolve_backend("auto", torch.device("cuda", 0)) == "gsplat"
    assert resolve_backend("reference", "cuda") == "reference"
    assert resolve_backend("gsplat", "cuda:0") == "gsplat"
    with pytest.raises(RasterizerBackendError, match="needs a CUDA device"):
        resolve_backend("gsplat", "cpu")
    with pytest.raises(RasterizerBackendError, match="unknown"):
        resolve_backend("cuda", "cpu")


def test_backend_rasterize_forwards_to_reference_on_cpu():
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(30, 24, 16, seed=2)
    args = (means, quats, scales, opacities, colors, viewmats, Ks, 24, 16)
    rgb, alpha, meta = rasterize(*args, render_mode="RGB+ED", eps2d=0.5, backend="auto")
    rgb_ref, alpha_ref, _ = reference_rasterization(*args, render_mode="RGB+ED", eps2d=0.5)
    torch.testing.assert_close(rgb, rgb_ref)
    torch.testing.assert_close(alpha, alpha_ref)
    assert rgb.shape[-1] == 4


# ---------------------------------------------------------------------------------------------------------------
# against gsplat CUDA
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA and gsplat's CUDA kernels")
@pytest.mark.parametrize(
    "sh_degree, render_mode, rasterize_mode", [(None, "RGB", "classic"), (3, "RGB+ED", "antialiased")]
)
def test_equals_gsplat_cuda(sh_degree, render_mode, rasterize_mode):
    from gsplat.rendering import rasterization

    width, height = 96, 72
    means, quats, scales, opacities, colors, viewmats, Ks = _random_scene(
        3000, width, height, n_cams=2, seed=0, device="cuda", max_radius=14
    )
    if sh_degree is not None:
        colors = 0.3 * torch.randn(3000, 16, 3, device="cuda", generator=torch.Generator("cuda").manual_seed(0))
    bg = torch.rand(2, 3, device="cuda")
    results = []
    for fn in (rasterization, reference_rasterization):
        params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
        rgb, alpha, meta = fn(
            *params,
            viewmats,
            Ks,
            width,
            height,
            sh_degree=sh_degree,
            packed=False,
            backgrounds=bg,
            render_mode=render_mode,
            rasterize_mode=rasterize_mode,
            absgrad=True,
        )
        meta["means2d"].retain_grad()
        g = torch.Generator("cuda").manual_seed(1)
        w_rgb = torch.randn(rgb.shape, device="cuda", generator=g)
        ((rgb * w_rgb).sum() + alpha.sum()).backward()
        results.append((rgb.detach(), alpha.detach(), meta, [p.grad for p in params]))
    (rgb_g, alpha_g, meta_g, grads_g), (rgb_r, alpha_r, meta_r, grads_r) = results
    assert torch.equal(meta_g["radii"], meta_r["radii"])
    assert (rgb_g - rgb_r).abs().max() < 2e-4 and (rgb_g - rgb_r).abs().mean() < 1e-6
    assert (alpha_g - alpha_r).abs().max() < 2e-4 and (alpha_g - alpha_r).abs().mean() < 1e-6
    for name, a, b in [
        ("means2d.grad", meta_g["means2d"].grad, meta_r["means2d"].grad),
        ("means2d.absgrad", meta_g["means2d"].absgrad, meta_r["means2d"].absgrad),
        *[(f"param{i}.grad", ga, gr) for i, (ga, gr) in enumerate(zip(grads_g, grads_r))],
    ]:
        rel = (a - b).norm() / b.norm().clamp_min(1e-12)
        assert rel < 1e-3, f"{name}: relative error {rel.item():.2e}"
