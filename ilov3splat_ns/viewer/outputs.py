"""What the viewer shows for a query: per-Gaussian values rendered in one pass, then composed per pixel.

A query (or a click) is answered once, per Gaussian; every frame then costs one extra rasterisation of five
channels, whatever the number of queries or instances:

    values = gaussian_values(relevancies, selected, labels)   # [N, 5], once per query
    rendered, _ = run.render(camera, values)                   # [H, W, 5], once per frame
    outputs = compose_outputs(rgb, rendered)                   # relevancy, selection, instances

``N`` Gaussians, ``Q`` queries, ``H x W`` pixels.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch
from torch import Tensor

HIGHLIGHT = (1.0, 0.83, 0.0)
"""Colour blended into selected pixels (nerfstudio's brand yellow, visible on most scenes)."""
HIGHLIGHT_MIX = 0.45
"""Share of the highlight colour in a selected pixel."""
DIM = 0.3
"""Brightness of unselected pixels in the `selection` output."""
SELECTED_COVERAGE = 0.5
"""A pixel is selected when the selected Gaussians make up at least this much of its opacity (the same rule as
`render_selection`, so the viewer highlights what `ilov3splat-query` writes as masks)."""
TIE = 0.5
"""LERF relevancy of a Gaussian as close to the query as to the closest canonical negative."""

CHANNELS = 5
"""relevancy, selected, instance colour (3)."""


def normalised_relevancy(relevancies: Sequence[Tensor]) -> Tensor:
    """[N] heat-map value per Gaussian: each query's LERF relevancy [N] mapped so a tie (0.5) or less is 0 and the
    query's most relevant Gaussian is 1; the maximum over queries."""
    heat = [((r.float() - TIE) / (r.float().max() - TIE).clamp_min(1e-6)).clamp(0, 1) for r in relevancies]
    return torch.stack(heat).amax(dim=0)


def gaussian_values(relevancy: Optional[Tensor], selected: Optional[Tensor], colors: Optional[Tensor], num: int,
                    device: torch.device) -> Tensor:  # fmt: skip
    """[N, 5] per-Gaussian channels: heat value [N] in [0, 1], selected bool [N], instance colour [N, 3] (zeros
    where a part is None)."""
    values = torch.zeros(num, CHANNELS, device=device)
    if relevancy is not None:
        values[:, 0] = relevancy.to(device).float()
    if selected is not None:
        values[:, 1] = selected.to(device).float()
    if colors is not None:
        values[:, 2:5] = colors.to(device).float()
    return values


def selected_pixels(rendered: Tensor) -> Tensor:
    """bool [H, W]: pixels of the selection, from the rendered [H, W, 5] channels."""
    return rendered[..., 1] >= SELECTED_COVERAGE


def highlighted_pixels(selection: Tensor, rgb: Tensor) -> Tensor:
    """bool [H, W]: the highlighted pixels of a `selection` output [H, W, 3], i.e. those not merely dimmed from the
    RGB render [H, W, 3] (exact: both come from the same arithmetic)."""
    return ~torch.isclose(selection, (DIM * rgb).clamp(0, 1), rtol=0, atol=1e-6).all(dim=-1)


def compose_outputs(rgb: Tensor, rendered: Tensor) -> Dict[str, Tensor]:
    """The viewer outputs from the RGB render [H, W, 3] and the rendered channels [H, W, 5].

    Returns:
        relevancy [H, W, 1] in [0, 1] (nerfstudio colour-maps it), selection [H, W, 3] (selected pixels blended
        with the highlight colour, the rest dimmed to DIM x RGB), instances [H, W, 3] (each instance's colour,
        composited over black).
    """
    highlight = torch.tensor(HIGHLIGHT, device=rgb.device, dtype=rgb.dtype)
    selected = selected_pixels(rendered)[..., None]
    selection = torch.where(selected, (1 - HIGHLIGHT_MIX) * rgb + HIGHLIGHT_MIX * highlight, DIM * rgb)
    return {
        "relevancy": rendered[..., 0:1].clamp(0, 1),
        "selection": selection.clamp(0, 1),
        "instances": rendered[..., 2:5].clamp(0, 1),
    }


@torch.no_grad()
def instance_along_ray(
    means: Tensor,
    log_scales: Tensor,
    opacities: Tensor,
    labels: Tensor,
    origin: Tensor,
    direction: Tensor,
    min_weight: float = 0.2,
) -> int:
    """The instance a viewer click hits: alpha-composite the Gaussians along the click ray front to back (each
    Gaussian as an isotropic blob of its largest axis) and return the instance label with the most weight.

    Args:
        means: [N, 3] Gaussian means. log_scales: [N, 3] log scales. opacities: [N] in [0, 1].
        labels: [N] instance labels, -1 = noise.
        origin: [3] ray origin. direction: [3] ray direction (any length).
        min_weight: below this accumulated weight on instances, the click hit nothing.

    Returns:
        The instance label, or -1 for empty space / noise.
    """
    direction = direction / direction.norm().clamp_min(1e-12)
    offset = means - origin
    depth = offset @ direction  # [N]
    distance2 = (offset.square().sum(-1) - depth.square()).clamp_min(0)
    sigma = torch.exp(log_scales).amax(dim=-1).clamp_min(1e-6)
    alpha = (opacities * torch.exp(-0.5 * distance2 / sigma.square())).clamp(max=0.999)
    hit = (depth > 0) & (alpha > 1.0 / 255)  # gsplat's alpha cut-off
    if not hit.any():
        return -1
    index = torch.nonzero(hit).reshape(-1)
    index = index[torch.argsort(depth[index])]
    a = alpha[index]
    transmittance = torch.cumprod(torch.cat([a.new_ones(1), 1 - a[:-1]]), 0)
    weight = transmittance * a
    hit_labels = labels[index].long()
    keep = hit_labels >= 0
    if not keep.any():
        return -1
    totals = torch.bincount(hit_labels[keep], weights=weight[keep])
    best = int(torch.argmax(totals))
    return best if float(totals[best]) >= min_weight else -1
