"""Field building blocks on top of the hash-grid kernels: the authors' grid defaults, several grids side by side,
and the scene contraction that maps Gaussian means into the grids' unit cube.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Tuple, Type

import torch
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn

from ilov3splat_ns.kernels.hash_grid import HashGridConfig, HashGridConfigError, HashGridEncoding


def ilov3splat_language_grids() -> Tuple[HashGridConfig, HashGridConfig]:
    """The authors' two grids (docs/method.md §3): 12 levels each, 2^19 entries, 16→128 and 128→512, 4 features."""
    common = dict(num_levels=12, features_per_level=4, log2_hashmap_size=19)
    return (
        HashGridConfig(base_resolution=16, max_resolution=128, **common),
        HashGridConfig(base_resolution=128, max_resolution=512, **common),
    )


@dataclass
class MultiGridConfig(InstantiateConfig):
    """Several hash grids evaluated at the same points, their features concatenated in order."""

    _target: Type = field(default_factory=lambda: MultiGridEncoding)
    grids: Tuple[HashGridConfig, ...] = field(default_factory=ilov3splat_language_grids)
    """The grids; the default is the authors' two grids (96-d code)."""

    @property
    def out_dim(self) -> int:
        """Sum of the grids' widths."""
        return sum(grid.out_dim for grid in self.grids)


class MultiGridEncoding(nn.Module):
    """Concatenation of several :class:`HashGridEncoding` (state_dict keys ``grids.{i}.params``).

    Args:
        config: the grids.
    """

    def __init__(self, config: MultiGridConfig) -> None:
        super().__init__()
        if len(config.grids) == 0:
            raise HashGridConfigError("MultiGridConfig.grids is empty; give at least one grid.")
        self.config = config
        self.grids = nn.ModuleList([HashGridEncoding(grid) for grid in config.grids])

    @property
    def out_dim(self) -> int:
        """Sum of the grids' widths."""
        return self.config.out_dim

    def forward(self, x: Tensor) -> Tensor:
        """[..., 3] positions in [0, 1] -> [..., out_dim], grid 0's features first."""
        return torch.cat([grid(x) for grid in self.grids], dim=-1)


def check_aabb(aabb: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """`aabb` as a [2, 3] tensor of `dtype`, checked (min < max on every axis) where it lives: on the CPU (nerfstudio's
    SceneBox stays there) the check costs no GPU sync."""
    aabb = torch.as_tensor(aabb, dtype=dtype)
    if aabb.shape != (2, 3):
        raise HashGridConfigError(f"aabb must be [2, 3] (min, max), got {tuple(aabb.shape)}.")
    if not bool((aabb[1] > aabb[0]).all()):
        raise HashGridConfigError(f"aabb max must exceed min on every axis, got {aabb.tolist()}; check the scene box.")
    return aabb


def contract_to_unit_cube(positions: Tensor, aabb: Tensor, contract: bool = False, checked: bool = False) -> Tensor:
    """Maps world positions into the hash grid's domain [0, 1]^3.

    Without contraction the scene box maps linearly onto [0, 1]^3 and points outside are clamped to its faces
    (nerfstudio's ``SceneBox.get_normalized_positions`` plus a clamp). With contraction, the box is first mapped
    to [-1, 1]^3 and mip-NeRF 360's contraction with the L∞ norm (nerfstudio's ``SceneContraction(order=inf)``)
    folds everything outside it into [-2, 2]^3, then ``(y + 2) / 4`` gives [0, 1]^3: the box itself occupies
    the centre [0.25, 0.75]^3.

    Args:
        positions: [..., 3] world positions.
        aabb: [2, 3] box (min corner, max corner), as nerfstudio's ``SceneBox.aabb``.
        contract: apply the L∞ scene contraction instead of clamping.
        checked: `aabb` already passed `check_aabb` (and is on the positions' device): skip the check, which on a
            GPU tensor would make the host wait for the GPU.

    Returns:
        [..., 3] positions in [0, 1].
    """
    # Checked where the box lives (nerfstudio's SceneBox stays on the CPU), then moved: checking after the move
    # would make every training step wait for the GPU.
    if not checked:
        aabb = check_aabb(aabb, positions.dtype)
    aabb = aabb.to(positions.device, positions.dtype)
    extent = aabb[1] - aabb[0]
    if not contract:
        unit = (positions - aabb[0]) / extent
    else:
        centred = (positions - (aabb[0] + aabb[1]) / 2) / (extent / 2)
        norm = centred.abs().amax(dim=-1, keepdim=True)
        # clamp the divisor so the unused branch of `where` cannot produce inf/nan gradients near the centre
        safe = norm.clamp_min(1.0)
        contracted = torch.where(norm < 1, centred, (2 - 1 / safe) * (centred / safe))
        unit = (contracted + 2) / 4
    return unit.clamp(0.0, 1.0)
