"""Pure-PyTorch 3D Gaussian rasterizer with gsplat 1.4.0's `rasterization` call surface and conventions.

It runs wherever PyTorch runs (CPU tests, machines without gsplat's CUDA kernels) and reproduces gsplat's output:
EWA pinhole projection with the `eps2d` low-pass (and the Mip-Splatting compensation in "antialiased" mode),
radius = ceil(3 sqrt(largest eigenvalue)), culling by depth / determinant / image bounds / `radius_clip`, SH colours
from the camera centre (+0.5, clamped at 0), front-to-back compositing by camera depth with
alpha = min(0.999, o exp(-sigma)) at pixel centres (x + 0.5, y + 0.5), Gaussians with alpha < 1/255 skipped, and a
pixel finished (that Gaussian excluded) as soon as the next transmittance would be <= 1e-4; a Gaussian reaches a
pixel only through the `tile_size` tiles its radius box overlaps, as in gsplat's tile intersection.

Scheme (why): projection, SH and the depth/ED bookkeeping are plain batched tensor ops differentiated by autograd.
Compositing is one `torch.autograd.Function` with a hand-written backward, like gsplat's CUDA pair:
- candidates per 8x8 sub-tile (a Gaussian is listed for a sub-tile only if its `tile_size` tile is in the
  Gaussian's gsplat tile range and the sub-tile meets the box where alpha >= 1/255 is possible), sorted by
  (sub-tile, depth) with one `torch.sort`; small sub-tiles keep the number of evaluated (pixel, Gaussian) pairs
  close to the pairs that really contribute;
- the lists are walked front to back in steps of `candidates_per_step` Gaussians for all still-active sub-tiles at
  once ([tiles, 64 pixels, step] tensors, chunked so no step holds more than `max_pairs_per_chunk` pairs), the
  transmittance within a step is a `cumprod` seeded with the carried per-pixel transmittance, and sub-tiles whose
  pixels are all finished drop out, so opaque scenes stop early as gsplat does;
- the backward walks the steps back to front and carries one scalar per pixel (the colour-gradient dot product of
  everything behind), so |dL/dmeans2d| per pixel (absgrad) comes for free; it reuses the forward's step values for
  the first `BACKWARD_CACHE_PAIRS` pairs (small renders: all of them; the tests' 112x84 training 133 -> 125 s) and
  recomputes the others from the per-step start transmittances, so memory stays bounded by that budget plus one
  chunk.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from typing_extensions import Literal

from ilov3splat_ns.errors import InternalError

#: Side of the square pixel blocks that share one candidate list (divides `tile_size`; see module docstring).
SUBTILE_SIZE = 8
#: Candidates per pixel evaluated in one compositing step.
CANDIDATES_PER_STEP = 32
#: Upper bound on (pixel, Gaussian) pairs held in memory at once within a step.
MAX_PAIRS_PER_CHUNK = 1 << 22
#: (pixel, Gaussian) pairs of a differentiable forward whose step values are kept for the backward (the first ones;
#: about 30 bytes a pair, ~250 MB at most); the backward recomputes the steps beyond. The same floats either way.
BACKWARD_CACHE_PAIRS = 1 << 23

ALPHA_MAX = 0.999  # gsplat 1.4.0 rasterize_to_pixels_fwd.cu: min(0.999f, opac * __expf(-sigma))
ALPHA_MIN = 1.0 / 255.0  # skipped below this
TRANSMITTANCE_MIN = 1e-4  # pixel done when the next transmittance would be <= this (that Gaussian excluded)

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")


class RasterizationInputError(InternalError):
    """Bad argument to `reference_rasterization` (the message names the argument and how to fix it)."""


# ---------------------------------------------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------------------------------------------


def quat_scale_to_covar(quats: Tensor, scales: Tensor) -> Tensor:
    """World-space covariances R S S^T R^T from unnormalised wxyz quaternions [N, 4] and scales [N, 3] -> [N, 3, 3]."""
    w, x, y, z = F.normalize(quats, p=2, dim=-1).unbind(-1)
    rotmats = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(quats.shape[:-1] + (3, 3))
    m = rotmats * scales[..., None, :]
    return m @ m.transpose(-1, -2)


def project_gaussians(
    means: Tensor,  # [N, 3]
    covars: Tensor,  # [N, 3, 3]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    calc_compensations: bool = False,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Optional[Tensor]]:
    """EWA pinhole projection as gsplat's fully_fused_projection (packed=False).

    Returns:
        radii [C, N] int32 (0 = culled), means2d [C, N, 2], depths [C, N] (camera z), conics [C, N, 3]
        (upper triangle of the inverse blurred 2D covariance), compensations [C, N] or None. Entries of culled
        Gaussians are finite but meaningless (gsplat leaves them uninitialised).
    """
    rot = viewmats[:, :3, :3]  # [C, 3, 3]
    trans = viewmats[:, :3, 3]  # [C, 3]
    means_c = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]  # [C, N, 3]
    covars_c = torch.einsum("cij,njk,clk->cnil", rot, covars, rot)  # [C, N, 3, 3]
    x, y, z = means_c.unbind(-1)
    # gsplat culls z < near or z > far; the others are replaced by safe values so culled entries cannot put
    # inf/nan into the backward pass (a zero gradient times inf is nan).
    depth_ok = (z >= near_plane) & (z <= far_plane)
    z_safe = torch.where(depth_ok, z, torch.ones_like(z))

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy
    # The Jacobian is evaluated at the mean clamped to 1.3x the field of view (as gsplat) so that Gaussians far
    # outside the frustum do not blow up.
    tx = z_safe * torch.minimum(torch.maximum(x / z_safe, -lim_x_neg), lim_x_pos)
    ty = z_safe * torch.minimum(torch.maximum(y / z_safe, -lim_y_neg), lim_y_pos)
    zeros = torch.zeros_like(z)
    jac = torch.stack(
        [fx / z_safe, zeros, -fx * tx / z_safe**2, zeros, fy / z_safe, -fy * ty / z_safe**2], dim=-1
    ).reshape(z.shape + (2, 3))
    cov2d = jac @ covars_c @ jac.transpose(-1, -2)  # [C, N, 2, 2]
    means2d = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=-1)  # [C, N, 2]

    a, b, d = cov2d[..., 0, 0], 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0]), cov2d[..., 1, 1]
    det_orig = a * d - b * b
    a, d = a + eps2d, d + eps2d  # low-pass filter: at least ~1 pixel footprint
    det = a * d - b * b
    valid = depth_ok & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([d / det_safe, -b / det_safe, a / det_safe], dim=-1)  # [C, N, 3]

    compensations = None
    if calc_compensations:
        ratio = det_orig / det_safe
        positive = ratio > 0
        compensations = torch.where(positive, torch.sqrt(torch.where(positive, ratio, torch.ones_like(ratio))), zeros)

    with torch.no_grad():
        half_trace = 0.5 * (a + d)
        v1 = half_trace + torch.sqrt(torch.clamp(half_trace**2 - det_safe, min=0.01))
        radius = torch.ceil(3.0 * torch.sqrt(v1))
        mx, my = means2d[..., 0], means2d[..., 1]
        on_image = (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        keep = valid & (radius > radius_clip) & on_image
        radii = torch.where(keep, radius, torch.zeros_like(radius)).int()
    return radii, means2d, z, conics, compensations


# ---------------------------------------------------------------------------------------------------------------
# Spherical harmonics
# ---------------------------------------------------------------------------------------------------------------


def _sh_bases(degree: int, dirs: Tensor) -> Tensor:
    """Real SH bases at unit directions [..., 3] -> [..., (degree+1)^2] (gsplat's / Sloan's ordering and signs)."""
    bases = [torch.full_like(dirs[..., 0], 0.2820947917738781)]
    if degree >= 1:
        x, y, z = dirs.unbind(-1)
        bases += [-0.48860251190292 * y, 0.48860251190292 * z, -0.48860251190292 * x]
    if degree >= 2:
        z2 = z * z
        tmp_b = -1.092548430592079 * z
        c1, s1 = x * x - y * y, 2 * x * y
        bases += [
            0.5462742152960395 * s1,
            tmp_b * y,
            0.9461746957575601 * z2 - 0.3153915652525201,
            tmp_b * x,
            0.5462742152960395 * c1,
        ]
    if degree >= 3:
        tmp_c = -2.285228997322329 * z2 + 0.4570457994644658
        tmp_b = 1.445305721320277 * z
        c2, s2 = x * c1 - y * s1, x * s1 + y * c1
        bases += [
            -0.5900435899266435 * s2,
            tmp_b * s1,
            tmp_c * y,
            z * (1.865881662950577 * z2 - 1.119528997770346),
            tmp_c * x,
            tmp_b * c1,
            -0.5900435899266435 * c2,
        ]
    if degree >= 4:
        tmp_d = z * (-4.683325804901025 * z2 + 2.007139630671868)
        tmp_c = 3.31161143515146 * z2 - 0.47308734787878
        tmp_b = -1.770130769779931 * z
        c3, s3 = x * c2 - y * s2, x * s2 + y * c2
        bases += [
            0.6258357354491763 * s3,
            tmp_b * s2,
            tmp_c * s1,
            tmp_d * y,
            1.984313483298443 * z2 * (1.865881662950577 * z2 - 1.119528997770346)
            - 1.006230589874905 * (0.9461746957575601 * z2 - 0.3153915652525201),
            tmp_d * x,
            tmp_c * c1,
            tmp_b * c2,
            0.6258357354491763 * c3,
        ]
    return torch.stack(bases, dim=-1)


def spherical_harmonics(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Evaluate SH of `degree` (0..4) along (unnormalised) dirs [..., 3] with coefficients [..., K, 3] -> [..., 3]."""
    if not 0 <= degree <= 4:
        raise RasterizationInputError(f"sh_degree={degree}: only degrees 0..4 are supported")
    num_bases = (degree + 1) ** 2
    bases = _sh_bases(degree, F.normalize(dirs, p=2, dim=-1))  # [..., num_bases]
    return (bases[..., None] * coeffs[..., :num_bases, :]).sum(dim=-2)


# ---------------------------------------------------------------------------------------------------------------
# Tile lists
# ---------------------------------------------------------------------------------------------------------------


@torch.no_grad()
def _build_tile_lists(
    means2d: Tensor,  # [C, N, 2]
    conics: Tensor,  # [C, N, 3]
    opacities: Tensor,  # [C, N]
    radii: Tensor,  # [C, N]
    depths: Tensor,  # [C, N]
    width: int,
    height: int,
    tile_size: int,
    subtile: int,
) -> Dict:
    """Depth-sorted candidate lists per sub-tile.

    A Gaussian is a candidate of a sub-tile when (1) the sub-tile lies in one of the `tile_size` tiles of the
    Gaussian's gsplat tile range (floor/ceil of (mean -+ radius) / tile_size, clamped to the grid) -- the only
    pixels gsplat ever composites it into -- and (2) the sub-tile meets the bounding box of the ellipse where
    o exp(-sigma) >= 1/255, outside which gsplat skips it anyway. (2) only prunes work.
    """
    C, N = radii.shape
    device = means2d.device
    n_sub_x, n_sub_y = math.ceil(width / subtile), math.ceil(height / subtile)
    tile_w, tile_h = math.ceil(width / tile_size), math.ceil(height / tile_size)
    per = tile_size // subtile

    mx, my = means2d[..., 0], means2d[..., 1]
    radius = radii.to(means2d.dtype)
    # (1) gsplat's tile range, computed the way isect_tiles.cu does it.
    tx0 = torch.floor(mx / tile_size - radius / tile_size).clamp(0, tile_w).long() * per
    tx1 = torch.ceil(mx / tile_size + radius / tile_size).clamp(0, tile_w).long() * per
    ty0 = torch.floor(my / tile_size - radius / tile_size).clamp(0, tile_h).long() * per
    ty1 = torch.ceil(my / tile_size + radius / tile_size).clamp(0, tile_h).long() * per
    # (2) alpha >= 1/255 needs sigma <= log(255 o); the ellipse 0.5 d^T conic d <= L has half-extents
    # sqrt(2 L cov_xx), sqrt(2 L cov_yy) with cov = conic^-1. 1% + 0.01 px margin covers rounding.
    ca, cb, cc = conics.unbind(-1)
    cdet = (ca * cc - cb * cb).clamp_min(1e-30)
    level = torch.log((opacities * 255.0).clamp_min(1e-30))
    visible = (radii > 0) & (opacities >= ALPHA_MIN) & (cdet > 1e-30)
    level = level.clamp_min(0.0)
    ext_x = torch.sqrt(2.0 * level * (cc / cdet).clamp_min(0.0)) * 1.01 + 0.01
    ext_y = torch.sqrt(2.0 * level * (ca / cdet).clamp_min(0.0)) * 1.01 + 0.01
    # pixel column j is reachable iff |j + 0.5 - mx| <= ext_x
    sx0 = torch.maximum(torch.floor(torch.ceil(mx - ext_x - 0.5).clamp(0, width) / subtile).long(), tx0)
    sx1 = torch.minimum(torch.floor(torch.floor(mx + ext_x - 0.5).clamp(-1, width - 1) / subtile).long() + 1, tx1)
    sy0 = torch.maximum(torch.floor(torch.ceil(my - ext_y - 0.5).clamp(0, height) / subtile).long(), ty0)
    sy1 = torch.minimum(torch.floor(torch.floor(my + ext_y - 0.5).clamp(-1, height - 1) / subtile).long() + 1, ty1)
    sx1, sy1 = sx1.clamp(max=n_sub_x), sy1.clamp(max=n_sub_y)
    span_x, span_y = (sx1 - sx0).clamp_min(0), (sy1 - sy0).clamp_min(0)
    counts = torch.where(visible, span_x * span_y, torch.zeros_like(span_x)).flatten()  # [C*N]

    # depth rank within each camera; ties keep the Gaussian order (gsplat's sort is stable over flat ids)
    order = torch.sort(depths.detach(), dim=1, stable=True).indices
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(N, device=device).expand(C, N))

    flat_ids = torch.arange(C * N, device=device).repeat_interleave(counts)  # [n_isects]
    n_isects = flat_ids.numel()
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(n_isects, device=device) - starts[flat_ids]
    span_x_flat = span_x.flatten()[flat_ids]
    sub_x = sx0.flatten()[flat_ids] + local % span_x_flat.clamp_min(1)
    sub_y = sy0.flatten()[flat_ids] + local // span_x_flat.clamp_min(1)
    cam = flat_ids // N
    tile_ids = (cam * n_sub_y + sub_y) * n_sub_x + sub_x  # flat sub-tile id over all cameras
    keys = tile_ids * N + rank.flatten()[flat_ids]
    keys, perm = torch.sort(keys)
    sorted_ids = flat_ids[perm]
    n_tiles = C * n_sub_y * n_sub_x
    tile_counts = torch.bincount(tile_ids, minlength=n_tiles)
    tile_starts = torch.cumsum(tile_counts, 0) - tile_counts

    # pixel coordinates of every sub-tile pixel (row-major inside the sub-tile)
    iy, ix = torch.meshgrid(torch.arange(subtile, device=device), torch.arange(subtile, device=device), indexing="ij")
    t_all = torch.arange(n_tiles, device=device)
    t_x = (t_all % n_sub_x)[:, None] * subtile + ix.flatten()[None]
    t_y = ((t_all // n_sub_x) % n_sub_y)[:, None] * subtile + iy.flatten()[None]
    inside = (t_x < width) & (t_y < height)  # [n_tiles, subtile^2]
    return {
        "sorted_ids": sorted_ids,
        "tile_counts": tile_counts,
        "tile_starts": tile_starts,
        "pix_x": t_x.to(means2d.dtype) + 0.5,
        "pix_y": t_y.to(means2d.dtype) + 0.5,
        "inside": inside,
        "tile_camera": t_all // (n_sub_y * n_sub_x),
        "n_sub_x": n_sub_x,
        "n_sub_y": n_sub_y,
        "n_isects": n_isects,
    }


def _tiles_to_image(
    values: Tensor, C: int, n_sub_y: int, n_sub_x: int, subtile: int, height: int, width: int
) -> Tensor:
    """[C*n_sub_y*n_sub_x, subtile^2, D] -> [C, height, width, D] (a fresh tensor, not a view)."""
    D = values.shape[-1]
    img = values.reshape(C, n_sub_y, n_sub_x, subtile, subtile, D).permute(0, 1, 3, 2, 4, 5)
    return img.reshape(C, n_sub_y * subtile, n_sub_x * subtile, D)[:, :height, :width].clone()


def _image_to_tiles(img: Tensor, n_sub_y: int, n_sub_x: int, subtile: int) -> Tensor:
    """[C, height, width, D] -> [C*n_sub_y*n_sub_x, subtile^2, D], zero padded."""
    C, H, W, D = img.shape
    img = F.pad(img, (0, 0, 0, n_sub_x * subtile - W, 0, n_sub_y * subtile - H))
    img = img.reshape(C, n_sub_y, subtile, n_sub_x, subtile, D).permute(0, 1, 3, 2, 4, 5)
    return img.reshape(C * n_sub_y * n_sub_x, subtile * subtile, D)


# ---------------------------------------------------------------------------------------------------------------
# Compositing
# ---------------------------------------------------------------------------------------------------------------


def _eval_step(lists: Dict, tiles: Tensor, step: int, per_step: int, means2d_f, conics_f, opac_f, T_start, done_start):
    """Alphas, inclusion and weights of candidates [step*per_step, (step+1)*per_step) for `tiles` [n].

    Returns a dict of [n, P, B] / [n, B] tensors (P pixels per tile, B = per_step).
    """
    first = lists["tile_starts"][tiles] + step * per_step  # [n]
    end = lists["tile_starts"][tiles] + lists["tile_counts"][tiles]
    cand = first[:, None] + torch.arange(per_step, device=tiles.device)[None]  # [n, B]
    present = cand < end[:, None]
    ids = lists["sorted_ids"][torch.where(present, cand, torch.zeros_like(cand))]
    ids = torch.where(present, ids, torch.zeros_like(ids))
    mean = means2d_f[ids]  # [n, B, 2]
    conic = conics_f[ids][:, None]  # [n, 1, B, 3]
    opac = opac_f[ids][:, None]  # [n, 1, B]
    dx = mean[:, None, :, 0] - lists["pix_x"][tiles][:, :, None]  # [n, P, B]
    dy = mean[:, None, :, 1] - lists["pix_y"][tiles][:, :, None]
    ca, cb, cc = conic[..., 0], conic[..., 1], conic[..., 2]
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    vis = torch.exp(-sigma)
    alpha_raw = opac * vis
    alpha = alpha_raw.clamp(max=ALPHA_MAX)
    valid = present[:, None, :] & (sigma >= 0) & (alpha >= ALPHA_MIN) & ~done_start[:, :, None]
    alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
    # sequential product seeded with the carried transmittance: the same float sequence as gsplat's T *= 1 - a
    trans = torch.cumprod(torch.cat([T_start[:, :, None], 1.0 - alpha], dim=-1), dim=-1)
    T_excl, T_incl = trans[..., :-1], trans[..., 1:]
    # T_incl never increases along the list, so "before the first failing candidate" is simply T_incl > 1e-4
    included = valid & (T_incl > TRANSMITTANCE_MIN)
    weights = torch.where(included, alpha * T_excl, torch.zeros_like(alpha))
    T_end = torch.where(included, T_incl, T_start[:, :, None]).amin(dim=-1)
    done_end = done_start | (valid & ~included).any(dim=-1)
    return {
        "ids": ids,
        "present": present,
        "dx": dx,
        "dy": dy,
        "ca": ca,
        "cb": cb,
        "cc": cc,
        "opac": opac,
        "vis": vis,
        "alpha_raw": alpha_raw,
        "alpha": alpha,
        "included": included,
        "T_excl": T_excl,
        "weights": weights,
        "T_end": T_end,
        "done_end": done_end,
    }


_BACKWARD_VALUES = ("ids", "present", "dx", "dy", "ca", "cb", "cc", "vis", "alpha_raw", "alpha", "included", "T_excl",
                    "weights")  # fmt: skip
"""The values of `_eval_step` the backward reads."""


def _chunks(tiles: Tensor, tiles_per_chunk: int) -> List[Tensor]:
    return list(torch.split(tiles, tiles_per_chunk)) if tiles.numel() else []


class _RasterizeToPixels(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, lists, dims, absgrad):
        C, N, D = colors.shape
        subtile, per_step, max_pairs, height, width = dims
        means2d_f = means2d.reshape(C * N, 2)
        conics_f = conics.reshape(C * N, 3)
        opac_f = opacities.reshape(C * N)
        colors_f = colors.reshape(C * N, D)
        n_tiles, P = lists["inside"].shape
        T = torch.ones(n_tiles, P, dtype=means2d.dtype, device=means2d.device)
        done = ~lists["inside"]
        out = torch.zeros(n_tiles, P, D, dtype=colors.dtype, device=colors.device)
        tiles_per_chunk = max(1, max_pairs // (P * per_step))
        steps = []  # per step: (active tiles, T at start, done at start) -- what the backward recomputes from
        kept = []  # per step and chunk: the step values the backward reads, or None (recomputed)
        budget = BACKWARD_CACHE_PAIRS if any(ctx.needs_input_grad[:5]) else 0
        n_steps = int(math.ceil(int(lists["tile_counts"].max().item()) / per_step)) if n_tiles else 0
        for step in range(n_steps):
            active = torch.nonzero((lists["tile_counts"] > step * per_step) & ~done.all(dim=1)).flatten()
            if active.numel() == 0:
                break
            steps.append((active, T[active], done[active]))
            kept.append([])
            for tiles in _chunks(active, tiles_per_chunk):
                r = _eval_step(lists, tiles, step, per_step, means2d_f, conics_f, opac_f, T[tiles], done[tiles])
                out[tiles] += torch.bmm(r["weights"], colors_f[r["ids"]])
                T[tiles] = r["T_end"]
                done[tiles] = r["done_end"]
                keep = r["weights"].numel() <= budget
                kept[-1].append({k: r[k] for k in _BACKWARD_VALUES} if keep else None)
                budget -= r["weights"].numel() if keep else 0
        T = torch.where(lists["inside"], T, torch.ones_like(T))
        if backgrounds is not None:
            out = out + T[:, :, None] * backgrounds[lists["tile_camera"]][:, None, :]
        geom = (C, lists["n_sub_y"], lists["n_sub_x"], subtile, height, width)
        render_colors = _tiles_to_image(out, *geom)
        render_alphas = _tiles_to_image((1.0 - T)[:, :, None], *geom)
        ctx.lists, ctx.dims, ctx.steps, ctx.absgrad, ctx.geom = lists, dims, steps, absgrad, geom
        ctx.kept = kept
        ctx.has_bg = backgrounds is not None
        ctx.save_for_backward(means2d, conics, colors, opacities, backgrounds if ctx.has_bg else None, T)
        return render_colors, render_alphas

    @staticmethod
    def backward(ctx, v_render_colors, v_render_alphas):
        means2d, conics, colors, opacities, backgrounds, T_final = ctx.saved_tensors
        lists, steps = ctx.lists, ctx.steps
        subtile, per_step, max_pairs, height, width = ctx.dims
        C, N, D = colors.shape
        M = C * N
        _, n_sub_y, n_sub_x, _, _, _ = ctx.geom
        means2d_f, conics_f = means2d.reshape(M, 2), conics.reshape(M, 3)
        opac_f, colors_f = opacities.reshape(M), colors.reshape(M, D)
        g_c = _image_to_tiles(v_render_colors.to(colors.dtype), n_sub_y, n_sub_x, subtile)  # [n_tiles, P, D]
        g_a = _image_to_tiles(v_render_alphas.to(colors.dtype), n_sub_y, n_sub_x, subtile)[..., 0]
        # d out / d alpha_k = T_k c_k - (sum_{j>k} w_j c_j + T_final bg) / (1 - alpha_k) and
        # d alpha_out / d alpha_k = T_final / (1 - alpha_k); per pixel only dot products with the colour gradient
        # are needed, so "everything behind k" is one carried scalar per pixel (`behind`).
        const = -T_final * g_a
        if ctx.has_bg:
            const = const + T_final * (g_c * backgrounds[lists["tile_camera"]][:, None, :]).sum(-1)
        behind = torch.zeros_like(T_final)
        # one extra row absorbs the padding candidates
        v_means2d = torch.zeros(M + 1, 2, dtype=means2d.dtype, device=means2d.device)
        v_means2d_abs = torch.zeros(M + 1, 2, dtype=means2d.dtype, device=means2d.device) if ctx.absgrad else None
        v_conics = torch.zeros(M + 1, 3, dtype=conics.dtype, device=conics.device)
        v_opac = torch.zeros(M + 1, dtype=opacities.dtype, device=opacities.device)
        v_colors = torch.zeros(M + 1, D, dtype=colors.dtype, device=colors.device)
        P = T_final.shape[1]
        tiles_per_chunk = max(1, max_pairs // (P * per_step))
        kept, ctx.kept = ctx.kept, None  # freed step by step below (a second backward recomputes)
        for step in reversed(range(len(steps))):
            active, T_start_all, done_start_all = steps[step]
            for chunk, lo in enumerate(range(0, active.numel(), tiles_per_chunk)):
                tiles = active[lo : lo + tiles_per_chunk]
                r = kept[step][chunk] if kept is not None else None
                if r is None:
                    T_start = T_start_all[lo : lo + tiles_per_chunk]
                    done_start = done_start_all[lo : lo + tiles_per_chunk]
                    r = _eval_step(lists, tiles, step, per_step, means2d_f, conics_f, opac_f, T_start, done_start)
                else:
                    kept[step][chunk] = None
                ids = torch.where(r["present"], r["ids"], torch.full_like(r["ids"], M))
                cand_colors = colors_f[r["ids"]]  # [n, B, D]
                gc = g_c[tiles]  # [n, P, D]
                s = torch.bmm(gc, cand_colors.transpose(1, 2))  # [n, P, B] colour-gradient . candidate colour
                ws = r["weights"] * s
                cum = torch.cumsum(ws, dim=-1)
                total = cum[..., -1:]
                behind_k = behind[tiles][:, :, None] + total - cum
                v_alpha = r["T_excl"] * s - (behind_k + const[tiles][:, :, None]) / (1.0 - r["alpha"])
                behind[tiles] += total[..., 0]
                v_colors.index_add_(0, ids.flatten(), torch.bmm(r["weights"].transpose(1, 2), gc).reshape(-1, D))
                # alpha = min(0.999, o * vis): no gradient through the clamp (gsplat: opac * vis <= 0.999)
                through = r["included"] & (r["alpha_raw"] <= ALPHA_MAX)
                v_alpha = torch.where(through, v_alpha, torch.zeros_like(v_alpha))
                v_opac.index_add_(0, ids.flatten(), (r["vis"] * v_alpha).sum(1).flatten())
                v_sigma = -r["alpha_raw"] * v_alpha
                dx, dy = r["dx"], r["dy"]
                v_conic = torch.stack(
                    [(0.5 * v_sigma * dx * dx).sum(1), (v_sigma * dx * dy).sum(1), (0.5 * v_sigma * dy * dy).sum(1)],
                    dim=-1,
                )
                v_conics.index_add_(0, ids.flatten(), v_conic.reshape(-1, 3))
                v_mx = v_sigma * (r["ca"] * dx + r["cb"] * dy)  # per pixel d L / d mean2d
                v_my = v_sigma * (r["cb"] * dx + r["cc"] * dy)
                v_means2d.index_add_(0, ids.flatten(), torch.stack([v_mx.sum(1), v_my.sum(1)], -1).reshape(-1, 2))
                if v_means2d_abs is not None:
                    v_abs = torch.stack([v_mx.abs().sum(1), v_my.abs().sum(1)], -1).reshape(-1, 2)
                    v_means2d_abs.index_add_(0, ids.flatten(), v_abs)
        if ctx.absgrad:
            # gsplat's convention: the summed per-pixel |dL/dmeans2d| lands on the means2d tensor itself
            means2d.absgrad = v_means2d_abs[:M].reshape(C, N, 2)
        v_backgrounds = None
        if ctx.has_bg and ctx.needs_input_grad[4]:
            per_tile = (T_final[:, :, None] * g_c).sum(1)  # [n_tiles, D]
            v_backgrounds = torch.zeros_like(backgrounds).index_add_(0, lists["tile_camera"], per_tile)
        return (
            v_means2d[:M].reshape(C, N, 2),
            v_conics[:M].reshape(C, N, 3),
            v_colors[:M].reshape(C, N, D),
            v_opac[:M].reshape(C, N),
            v_backgrounds,
            None,
            None,
            None,
        )


def reference_rasterize_to_pixels(
    means2d: Tensor,  # [C, N, 2]
    conics: Tensor,  # [C, N, 3]
    colors: Tensor,  # [C, N, D]
    opacities: Tensor,  # [C, N]
    radii: Tensor,  # [C, N]
    depths: Tensor,  # [C, N]
    width: int,
    height: int,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,  # [C, D]
    absgrad: bool = False,
    subtile_size: Optional[int] = None,
    candidates_per_step: Optional[int] = None,
    max_pairs_per_chunk: Optional[int] = None,
) -> Tuple[Tensor, Tensor, int]:
    """Composite projected Gaussians front to back (gsplat's rasterize_to_pixels, packed=False).

    Differentiable in means2d, conics, colors, opacities and backgrounds; with absgrad=True the backward pass sets
    `means2d.absgrad` [C, N, 2] (per pixel |dL/dmeans2d| summed over pixels, per component).

    Returns:
        render_colors [C, height, width, D], render_alphas [C, height, width, 1], number of (sub-tile, Gaussian)
        intersections.
    """
    # the module-level defaults are read at call time so they can be tuned (or patched in tests) globally
    subtile_size = SUBTILE_SIZE if subtile_size is None else subtile_size
    candidates_per_step = CANDIDATES_PER_STEP if candidates_per_step is None else candidates_per_step
    max_pairs_per_chunk = MAX_PAIRS_PER_CHUNK if max_pairs_per_chunk is None else max_pairs_per_chunk
    subtile = math.gcd(int(tile_size), int(subtile_size))
    lists = _build_tile_lists(means2d, conics, opacities, radii, depths, width, height, tile_size, subtile)
    dims = (subtile, int(candidates_per_step), int(max_pairs_per_chunk), height, width)
    render_colors, render_alphas = _RasterizeToPixels.apply(
        means2d, conics, colors, opacities, backgrounds, lists, dims, absgrad
    )
    return render_colors, render_alphas, lists["n_isects"]


# ---------------------------------------------------------------------------------------------------------------
# gsplat.rendering.rasterization counterpart
# ---------------------------------------------------------------------------------------------------------------


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, covars, backgrounds, D_out):
    N = means.shape[0] if means.dim() == 2 else -1
    C = viewmats.shape[0] if viewmats.dim() == 3 else -1
    if means.dim() != 2 or means.shape[1] != 3:
        raise RasterizationInputError(f"means must be [N, 3], got {tuple(means.shape)}")
    if covars is None:
        if quats is None or tuple(quats.shape) != (N, 4):
            got = None if quats is None else tuple(quats.shape)
            raise RasterizationInputError(f"quats must be [N={N}, 4] (wxyz), got {got}")
        if scales is None or tuple(scales.shape) != (N, 3):
            got = None if scales is None else tuple(scales.shape)
            raise RasterizationInputError(f"scales must be [N={N}, 3], got {got}")
    elif tuple(covars.shape) != (N, 3, 3):
        raise RasterizationInputError(f"covars must be [N={N}, 3, 3], got {tuple(covars.shape)}")
    if tuple(opacities.shape) != (N,):
        raise RasterizationInputError(f"opacities must be [N={N}], got {tuple(opacities.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4):
        raise RasterizationInputError(f"viewmats must be [C, 4, 4] world-to-camera, got {tuple(viewmats.shape)}")
    if tuple(Ks.shape) != (C, 3, 3):
        raise RasterizationInputError(f"Ks must be [C={C}, 3, 3], got {tuple(Ks.shape)}")
    if sh_degree is None:
        if not ((colors.dim() == 2 and colors.shape[0] == N) or (colors.dim() == 3 and colors.shape[:2] == (C, N))):
            raise RasterizationInputError(
                f"colors must be [N={N}, D] or [C={C}, N, D] when sh_degree is None, got {tuple(colors.shape)}"
            )
    else:
        ok = (colors.dim() == 3 and colors.shape[0] == N and colors.shape[2] == 3) or (
            colors.dim() == 4 and colors.shape[:2] == (C, N) and colors.shape[3] == 3
        )
        if not ok:
            raise RasterizationInputError(
                f"colors must be SH coefficients [N={N}, K, 3] or [C={C}, N, K, 3] with sh_degree set, "
                f"got {tuple(colors.shape)}"
            )
        if (sh_degree + 1) ** 2 > colors.shape[-2]:
            raise RasterizationInputError(
                f"sh_degree={sh_degree} needs K >= {(sh_degree + 1) ** 2} SH coefficients, "
                f"colors has K={colors.shape[-2]}"
            )
    if backgrounds is not None and tuple(backgrounds.shape) != (C, D_out):
        raise RasterizationInputError(f"backgrounds must be [C={C}, D={D_out}], got {tuple(backgrounds.shape)}")


def reference_rasterization(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [(C,) N, D] or [(C,) N, K, 3]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = False,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"] = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    channel_chunk: int = 32,
    distributed: bool = False,
    camera_model: Literal["pinhole", "ortho", "fisheye"] = "pinhole",
    covars: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Dict]:
    """Rasterize N 3D Gaussians to C images, with the arguments and outputs of `gsplat.rendering.rasterization`.

    Only packed=False, pinhole cameras and distributed=False are supported (the default of `packed` is False here,
    unlike gsplat). `sparse_grad` and `channel_chunk` are accepted and ignored (all channels go in one pass);
    `tile_size` is honoured because it decides which pixels a Gaussian can reach, exactly as in gsplat.

    Returns:
        render_colors [C, height, width, X] (X = D, 1 or D + 1 by render_mode), render_alphas [C, height, width, 1],
        meta: `means2d` [C, N, 2] (non-leaf; `retain_grad()` gives dL/dmeans2d; with absgrad=True backward sets
        `means2d.absgrad`), `radii` [C, N] int32 (0 = culled), `depths` [C, N], `conics` [C, N, 3], `opacities`
        [C, N] (times the compensation when antialiased), `camera_ids` / `gaussian_ids` None, `width`, `height`,
        `n_cameras`, `tile_size`, `tile_width`, `tile_height`, `tiles_per_gauss` [C, N], `n_isects` (sub-tile
        intersections of this implementation), `compensations` ([C, N] or None).
    """
    if packed:
        raise RasterizationInputError("packed=True is not supported by the reference rasterizer; pass packed=False")
    if distributed:
        raise RasterizationInputError("distributed=True is not supported by the reference rasterizer")
    if camera_model != "pinhole":
        raise RasterizationInputError(f"camera_model={camera_model!r}: the reference rasterizer supports 'pinhole'")
    if render_mode not in RENDER_MODES:
        raise RasterizationInputError(f"render_mode={render_mode!r}: expected one of {RENDER_MODES}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise RasterizationInputError(f"rasterize_mode={rasterize_mode!r}: expected 'classic' or 'antialiased'")
    if tile_size <= 0:
        raise RasterizationInputError(f"tile_size={tile_size}: must be a positive integer")
    del sparse_grad, channel_chunk  # accepted for call compatibility

    C = viewmats.shape[0]
    color_dim = 3 if sh_degree is not None else colors.shape[-1]
    out_dim = {"RGB": color_dim, "D": 1, "ED": 1, "RGB+D": color_dim + 1, "RGB+ED": color_dim + 1}[render_mode]
    bg_dim = color_dim if render_mode in ("RGB", "RGB+D", "RGB+ED") else None
    _check_inputs(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        sh_degree,
        covars,
        backgrounds,
        bg_dim if bg_dim is not None else (backgrounds.shape[-1] if backgrounds is not None else 1),
    )

    if covars is None:
        covars = quat_scale_to_covar(quats, scales)
    radii, means2d, depths, conics, compensations = project_gaussians(
        means,
        covars,
        viewmats,
        Ks,
        width,
        height,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
        radius_clip=radius_clip,
        calc_compensations=(rasterize_mode == "antialiased"),
    )
    opacities_cn = opacities.repeat(C, 1)  # [C, N]
    if compensations is not None:
        opacities_cn = opacities_cn * compensations

    if sh_degree is None:
        colors_cn = colors.expand(C, -1, -1) if colors.dim() == 2 else colors  # [C, N, D]
    else:
        campos = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3]
        dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
        shs = colors.expand(C, -1, -1, -1) if colors.dim() == 3 else colors  # [C, N, K, 3]
        colors_cn = torch.clamp_min(spherical_harmonics(sh_degree, dirs, shs) + 0.5, 0.0)

    # as gsplat: the depth channel composites with background 0 (D/ED modes ignore the given backgrounds)
    if render_mode in ("RGB+D", "RGB+ED"):
        colors_cn = torch.cat([colors_cn, depths[..., None]], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(C, 1)], dim=-1)
    elif render_mode in ("D", "ED"):
        colors_cn = depths[..., None]
        backgrounds = None

    render_colors, render_alphas, n_isects = reference_rasterize_to_pixels(
        means2d,
        conics,
        colors_cn.contiguous(),
        opacities_cn,
        radii,
        depths,
        width,
        height,
        tile_size=tile_size,
        backgrounds=backgrounds,
        absgrad=absgrad,
    )
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )

    tile_width, tile_height = math.ceil(width / tile_size), math.ceil(height / tile_size)
    with torch.no_grad():
        mx, my, r = means2d[..., 0], means2d[..., 1], radii.to(means2d.dtype)
        # gsplat's tiles_per_gauss: size of the clamped floor/ceil tile range
        tx, ty, tr = mx / tile_size, my / tile_size, r / tile_size
        span_x = (tx + tr).ceil().clamp(0, tile_width) - (tx - tr).floor().clamp(0, tile_width)
        span_y = (ty + tr).ceil().clamp(0, tile_height) - (ty - tr).floor().clamp(0, tile_height)
        tiles_per_gauss = (span_x * span_y * (radii > 0)).int()
    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opacities_cn,
        "compensations": compensations,
        "tile_width": tile_width,
        "tile_height": tile_height,
        "tiles_per_gauss": tiles_per_gauss,
        "n_isects": n_isects,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
    }
    assert render_colors.shape[-1] == out_dim
    return render_colors, render_alphas, meta
