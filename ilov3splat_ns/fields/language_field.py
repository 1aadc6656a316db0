"""Language field: a hash-grid encoding at each Gaussian's mean, squeezed to a compact per-Gaussian code.

The code, not the 96-d encoding, is what gets rasterised: rendering cost grows with the channel count (docs/method.md
§9), so the per-pixel `LanguageDecoder` sees a low-dimensional code and lifts it to CLIP space.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

import torch
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from ilov3splat_ns.fields.encoding import MultiGridConfig, MultiGridEncoding, check_aabb, contract_to_unit_cube
from ilov3splat_ns.fields.mlp import make_mlp


@dataclass
class LanguageFieldConfig(InstantiateConfig):
    """Hash grid(s) at the Gaussian means followed by a small MLP to a compact code."""

    _target: Type = field(default_factory=lambda: LanguageField)
    grids: MultiGridConfig = field(default_factory=MultiGridConfig)
    """Hash grids evaluated at the contracted means; the default is the authors' two grids (96-d)."""
    code_dim: int = 16
    """Width of the rasterised per-Gaussian code (the main lever on speed; authors rasterise the 96-d encoding)."""
    hidden_dim: int = 64
    """Hidden width of the encoding-to-code MLP."""
    num_hidden_layers: int = 1
    """Hidden layers of the encoding-to-code MLP."""
    contract: bool = False
    """Fold space outside the scene box with the L-inf scene contraction instead of clamping to the box."""
    recompute: bool = False
    """Recompute the encoding and code MLP in the backward instead of keeping their activations ([N, 96] float32
    encoding plus hidden layers, ~0.6 KB a Gaussian); off by default: at 300k Gaussians it saved 131 MB of a
    joint step's peak, but not lego-400's training peak, and costs one more forward (docs/performance.md)."""


class LanguageField(nn.Module):
    """Per-Gaussian language code from positions.

    Args:
        config: the field's configuration.
    """

    def __init__(self, config: LanguageFieldConfig) -> None:
        super().__init__()
        self.config = config
        self.encoding = MultiGridEncoding(config.grids)
        self.to_code = make_mlp(
            in_dim=self.encoding.out_dim,
            hidden_dim=config.hidden_dim,
            num_hidden_layers=config.num_hidden_layers,
            out_dim=config.code_dim,
            implementation="torch",
        )

    def forward(self, means: Tensor, aabb: Tensor) -> Tensor:
        """[N, 3] world-space means, [2, 3] scene box → [N, code_dim] codes."""
        unit = contract_to_unit_cube(means, self._device_aabb(aabb, means), contract=self.config.contract, checked=True)
        if self.config.recompute and torch.is_grad_enabled():
            # only `unit` [N, 3] is kept; the hash-grid kernels recompute their corners in the backward anyway
            return checkpoint(self._codes, unit, use_reentrant=False, preserve_rng_state=False)
        return self._codes(unit)

    def _device_aabb(self, aabb: Tensor, means: Tensor) -> Tensor:
        """The box checked and on the means' device, copied there once per box: a copy from pageable host memory at
        every step would make the host wait for the GPU each time (the scene box is fixed during training)."""
        aabb = torch.as_tensor(aabb)
        # a host box is keyed by its values (reading 6 host floats costs nothing), a device one by its storage
        values = tuple(aabb.flatten().tolist()) if aabb.device.type == "cpu" else (aabb.data_ptr(), aabb._version)
        key = (aabb.device, tuple(aabb.shape), values, means.device, means.dtype)
        cached = getattr(self, "_aabb_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        checked = check_aabb(aabb, means.dtype).to(means.device)
        self._aabb_cache = (key, checked)
        return checked

    def _codes(self, unit: Tensor) -> Tensor:
        return self.to_code(self.encoding(unit))
