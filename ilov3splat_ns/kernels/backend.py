"""Choice between gsplat's CUDA rasterizer and the pure-PyTorch reference, with one call surface.

`rasterize(..., backend=...)` takes exactly the arguments of `gsplat.rendering.rasterization` (1.4.0) and forwards
them unchanged to the chosen implementation. gsplat is imported only when it is used, so CPU-only code paths (tests,
the synthetic scene tools) never touch its CUDA extension.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple, Union

import torch
from torch import Tensor
from typing_extensions import Literal

from ilov3splat_ns.errors import Ilov3SplatError

BackendName = Literal["auto", "gsplat", "reference"]
BACKENDS = ("auto", "gsplat", "reference")


class RasterizerBackendError(Ilov3SplatError):
    """Unknown backend name, or a backend that cannot run on the requested device."""


def resolve_backend(name: str, device: Union[str, torch.device]) -> Literal["gsplat", "reference"]:
    """Map a backend name to the implementation that will run on `device`.

    "auto" picks gsplat on CUDA devices and the reference rasterizer otherwise; "gsplat" on a non-CUDA device is
    an error (its kernels are CUDA-only).
    """
    if name not in BACKENDS:
        raise RasterizerBackendError(f"rasterizer backend {name!r} is unknown; use one of {', '.join(BACKENDS)}")
    device_type = torch.device(device).type
    if name == "auto":
        return "gsplat" if device_type == "cuda" else "reference"
    if name == "gsplat" and device_type != "cuda":
        raise RasterizerBackendError(
            f"rasterizer backend 'gsplat' needs a CUDA device but the Gaussians are on {device_type!r}; "
            "use backend 'reference' (or 'auto') on this device"
        )
    return name  # type: ignore[return-value]


def rasterize(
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
    backend: BackendName = "auto",
) -> Tuple[Tensor, Tensor, Dict]:
    """`gsplat.rendering.rasterization` on the chosen backend (see that function for the arguments).

    `packed` defaults to False (the layout splatfacto uses and the only one the reference supports), and is passed
    explicitly so both backends return [C, N, ...] meta tensors.

    Returns:
        render_colors [C, height, width, X], render_alphas [C, height, width, 1], meta dict.
    """
    kwargs = dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=colors,
        viewmats=viewmats,
        Ks=Ks,
        width=width,
        height=height,
        near_plane=near_plane,
        far_plane=far_plane,
        radius_clip=radius_clip,
        eps2d=eps2d,
        sh_degree=sh_degree,
        packed=packed,
        tile_size=tile_size,
        backgrounds=backgrounds,
        render_mode=render_mode,
        sparse_grad=sparse_grad,
        absgrad=absgrad,
        rasterize_mode=rasterize_mode,
        channel_chunk=channel_chunk,
    )
    if resolve_backend(backend, means.device) == "gsplat":
        from gsplat.rendering import rasterization

        return rasterization(**kwargs)
    from ilov3splat_ns.kernels.reference_rasterizer import reference_rasterization

    return reference_rasterization(**kwargs)


def spherical_harmonics(degree: int, dirs: Tensor, coeffs: Tensor, backend: BackendName = "auto") -> Tensor:
    """View-dependent colour from SH coefficients on the chosen backend (gsplat's `spherical_harmonics` or the
    reference's), for callers that evaluate colours before rasterising them as plain channels.

    Args:
        degree: SH degree to use (coefficients beyond it are ignored).
        dirs: [..., 3] view directions (camera centre to Gaussian; normalised inside).
        coeffs: [..., K, 3] SH coefficients.

    Returns:
        [..., 3] colours (without gsplat's +0.5 offset and clamp, which the caller applies).
    """
    if resolve_backend(backend, coeffs.device) == "gsplat":
        from gsplat import spherical_harmonics as gsplat_spherical_harmonics

        return gsplat_spherical_harmonics(degree, dirs, coeffs)
    from ilov3splat_ns.kernels.reference_rasterizer import spherical_harmonics as reference_spherical_harmonics

    return reference_spherical_harmonics(degree, dirs, coeffs)


@torch.no_grad()
def visible_gaussians(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    backend: BackendName = "auto",
) -> Tensor:
    """[N] bool: Gaussians whose projection survives culling (radii > 0) in at least one of the C cameras.

    Runs the projection `rasterize` runs (gsplat's `fully_fused_projection`, or the reference's
    `project_gaussians`) with the same arguments, so with the same inputs it keeps exactly the Gaussians the
    render can touch; culled ones get no gradient from the render. A cheap pass (no tiles, no pixels), used to
    evaluate per-Gaussian features only where the render needs them.
    """
    if resolve_backend(backend, means.device) == "gsplat":
        from gsplat import fully_fused_projection

        radii = fully_fused_projection(
            means, None, quats, scales, viewmats, Ks, width, height, eps2d=eps2d, near_plane=near_plane,
            far_plane=far_plane, radius_clip=radius_clip, packed=False,
            calc_compensations=(rasterize_mode == "antialiased"),
        )[0]  # fmt: skip
    else:
        from ilov3splat_ns.kernels.reference_rasterizer import project_gaussians, quat_scale_to_covar

        radii = project_gaussians(
            means, quat_scale_to_covar(quats, scales), viewmats, Ks, width, height, eps2d=eps2d,
            near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip,
            calc_compensations=(rasterize_mode == "antialiased"),
        )[0]  # fmt: skip
    # gsplat 1.4 returns [C, N]; later versions [C, N, 2] (culled: both zero)
    radii = radii.reshape(viewmats.shape[0], means.shape[0], -1)
    return (radii > 0).all(dim=-1).any(dim=0)


def blending_weight_sums(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    viewmats: Tensor,  # [1, 4, 4]
    Ks: Tensor,  # [1, 3, 3]
    width: int,
    height: int,
    pixel_values: Tensor,  # [H, W, C]
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    backend: BackendName = "auto",
) -> Tuple[Tensor, Dict]:
    """Per Gaussian i, sum over the camera's pixels p of its blending weight w_i(p) = T_i(p) alpha_i(p) times
    `pixel_values` [H, W, C]: ([N, C], the render's meta).

    A render of values v [N, C] is linear in them, render(p) = sum_i w_i(p) v_i, so the gradient of
    sum_p <render(p), pixel_values(p)> with respect to v is exactly these sums: one backward of the same rasteriser
    (gsplat or the reference), all channels at once, no per-pixel contribution lists. The geometry is detached.
    """
    if tuple(pixel_values.shape[:2]) != (height, width) or pixel_values.ndim != 3:
        raise RasterizerBackendError(f"pixel_values must be [{height}, {width}, C], got {tuple(pixel_values.shape)}")
    values = torch.zeros(means.shape[0], pixel_values.shape[-1], device=means.device, requires_grad=True)
    with torch.enable_grad():
        render, _, meta = rasterize(
            means=means.detach(), quats=quats.detach(), scales=scales.detach(), opacities=opacities.detach(),
            colors=values, viewmats=viewmats, Ks=Ks, width=width, height=height, packed=False,
            rasterize_mode=rasterize_mode, backend=backend,
        )  # fmt: skip
        render[0].backward(pixel_values.to(means.device, torch.float32))
    assert values.grad is not None
    return values.grad, meta
