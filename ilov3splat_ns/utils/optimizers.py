"""nerfstudio's Adam optimiser config with torch's fused Adam kernel on CUDA.

The default (foreach) Adam launches about a dozen kernels per parameter group and step and allocates a temporary the
size of the group's parameters (its sqrt of the second moment): 140 MB for the authors' hash tables, part of the
joint model's peak memory beside splatfacto's. The fused kernel does the whole update in one launch per group with
no temporary; the update is the same arithmetic (tests/test_optimizers.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from nerfstudio.engine.optimizers import AdamOptimizerConfig


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """Adam (nerfstudio's `AdamOptimizerConfig`) using torch's fused implementation where the parameters are on CUDA."""

    fused: Optional[bool] = None
    """torch's single-kernel Adam; None: on when every parameter is on CUDA, torch's default elsewhere."""

    def setup(self, params) -> torch.optim.Optimizer:
        """The optimiser over ``params`` (tensors or param-group dicts)."""
        params = list(params)
        kwargs = vars(self).copy()
        kwargs.pop("_target")
        kwargs.pop("max_norm")
        if kwargs["fused"] is None:
            tensors = [t for p in params for t in (p["params"] if isinstance(p, dict) else [p])]
            kwargs["fused"] = True if tensors and all(t.is_cuda for t in tensors) else None
        return self._target(params, **kwargs)
