"""Per-Gaussian language stored with the Gaussians (a lifted run, `ilov3splat-lift`) instead of the hash-grid field.

A lifted Gaussian's code is its blending-weighted mean of the view targets, in a k-dimensional orthonormal basis of
the scene's CLIP embeddings (`basis` [k, D]), as S + 1 blocks of k: the mask part (already times the hybrid target's
mask weight and the Gaussian's masked fraction) and one tile part per pyramid scale (times its tile coefficient).
Decoding at a tile scale adds the mask part to the tile part interpolated linearly between the two nearest cached
scales (clamped to their range) and maps it back to CLIP space: the per-Gaussian mean of the hybrid targets
`data/targets.py` builds per pixel, normalised (docs/lifting.md).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ilov3splat_ns.errors import InternalError


class LiftedCodeError(InternalError):
    """Lifted codes of the wrong width."""


class LiftedLanguage(nn.Module):
    """The decoder of lifted language codes: a fixed basis and the pyramid's scales (buffers, kept in checkpoints).

    Args:
        rank: k, rows of the basis.
        clip_dim: D of the CLIP embeddings.
        pyramid_scales: [S] increasing tile scales of the cache's pyramid (empty: mask part only).
    """

    def __init__(self, rank: int, clip_dim: int, pyramid_scales: Sequence[float]) -> None:
        super().__init__()
        self.rank, self.clip_dim = int(rank), int(clip_dim)
        self.register_buffer("basis", torch.zeros(self.rank, self.clip_dim))
        self.register_buffer("scales", torch.tensor([float(s) for s in pyramid_scales], dtype=torch.float32))

    @property
    def num_scales(self) -> int:
        return int(self.scales.shape[0])

    @property
    def code_dim(self) -> int:
        """Width of a Gaussian's code: k (mask part) + S k (tile parts)."""
        return self.rank * (1 + self.num_scales)

    def combine(self, codes: Tensor, scale: float) -> Tensor:
        """[M, k] the mask part plus the tile part at `scale`, in the basis (before mapping to CLIP space)."""
        if codes.ndim != 2 or codes.shape[1] != self.code_dim:
            raise LiftedCodeError(f"lifted codes must be [M, {self.code_dim}], got {tuple(codes.shape)}")
        k, scales = self.rank, self.scales
        combined = codes[:, :k]
        if self.num_scales == 0:
            return combined
        tiles = codes[:, k:].reshape(codes.shape[0], self.num_scales, k)
        if self.num_scales == 1:
            return combined + tiles[:, 0]
        s = min(max(float(scale), float(scales[0])), float(scales[-1]))
        low = int(torch.searchsorted(scales, torch.tensor(s), right=True).clamp(1, self.num_scales - 1)) - 1
        t = (s - float(scales[low])) / (float(scales[low + 1]) - float(scales[low]))
        return combined + (1 - t) * tiles[:, low] + t * tiles[:, low + 1]

    def forward(self, codes: Tensor, scale: float) -> Tensor:
        """[M, D] unit CLIP-space embeddings of codes [M, code_dim] at a tile scale (zeros for an unseen Gaussian)."""
        return F.normalize(self.combine(codes.float(), scale) @ self.basis.to(codes.device), dim=-1)
