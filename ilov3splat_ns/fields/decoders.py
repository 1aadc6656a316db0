"""Small per-pixel decoders of the semantic channels (docs/method.md §3, §5).

Both take any leading shape ``[..., in_dim]``: rendered pixels ``[P, C]`` during training, an image
``[H, W, C]``, or per-Gaussian codes ``[N, C]`` at query time.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ilov3splat_ns.errors import InternalError
from ilov3splat_ns.fields.mlp import make_mlp


class DecoderInputError(InternalError):
    """A decoder received an input of the wrong shape."""


def _check_last_dim(name: str, tensor: Tensor, expected: int) -> None:
    if tensor.ndim < 1 or tensor.shape[-1] != expected:
        raise DecoderInputError(
            f"{name} input must be [..., {expected}], got {tuple(tensor.shape)}; "
            f"check the rendered feature channels against the decoder's in_dim."
        )


class LanguageOutput(NamedTuple):
    """Output of :class:`LanguageDecoder`."""

    embedding: Tensor
    """[..., clip_dim] unit-norm CLIP-space embedding."""
    scale: Optional[Tensor]
    """[..., 1] predicted scale in (0, 1) (paper variant), None when the scale was an input."""


class LanguageDecoder(nn.Module):
    """Projection MLP from the rendered compact language code to CLIP space.

    Two variants (docs/method.md §3):
    - ``scale_conditioned=True`` (authors' settings, LERF-style): input = code ⊕ scale, the scale being the tile
      fraction of the image (in [0.05, 0.5] during training); 256 wide, 3 hidden layers.
    - ``scale_conditioned=False`` (paper: f_CLIP, scale = MLP(f_lang)): input = code; the MLP also predicts the
      scale, squashed by a sigmoid into (0, 1) so it lives on the same tile-fraction axis.

    Args:
        code_dim: channels of the rendered code.
        clip_dim: CLIP embedding dimension (512 for ViT-B-16).
        hidden_dim: hidden width.
        num_hidden_layers: number of hidden layers.
        scale_conditioned: take the scale as input (True) or predict it (False).
    """

    def __init__(
        self,
        code_dim: int,
        clip_dim: int = 512,
        hidden_dim: int = 256,
        num_hidden_layers: int = 3,
        scale_conditioned: bool = True,
    ) -> None:
        super().__init__()
        self.code_dim = code_dim
        self.clip_dim = clip_dim
        self.scale_conditioned = scale_conditioned
        in_dim = code_dim + 1 if scale_conditioned else code_dim
        out_dim = clip_dim if scale_conditioned else clip_dim + 1
        self.mlp = make_mlp(in_dim, hidden_dim, num_hidden_layers, out_dim, implementation="torch")

    def forward(self, code: Tensor, scale: Union[Tensor, float, None] = None) -> LanguageOutput:
        """Decode codes to unit-norm CLIP embeddings.

        Args:
            code: [..., code_dim] rendered (or per-Gaussian) language codes.
            scale: when scale-conditioned, [..., 1] per-pixel scales, or a float / one-element tensor used for
                every pixel (e.g. one scale of a query sweep). Must be None otherwise.

        Returns:
            LanguageOutput(embedding [..., clip_dim], scale [..., 1] or None).
        """
        _check_last_dim("LanguageDecoder", code, self.code_dim)
        if self.scale_conditioned:
            if scale is None:
                raise DecoderInputError(
                    "this LanguageDecoder is scale-conditioned; pass `scale` "
                    "([..., 1] or a float), or build it with scale_conditioned=False."
                )
            scale = torch.as_tensor(scale, dtype=code.dtype, device=code.device)
            if scale.numel() == 1:
                scale = scale.reshape(1).expand(*code.shape[:-1], 1)
            elif scale.shape != (*code.shape[:-1], 1):
                raise DecoderInputError(
                    f"`scale` must be [..., 1] matching code "
                    f"{tuple(code.shape)}, or a single value; got {tuple(scale.shape)}."
                )
            raw = self.mlp(torch.cat([code, scale], dim=-1))
            return LanguageOutput(embedding=F.normalize(raw, dim=-1), scale=None)
        if scale is not None:
            raise DecoderInputError(
                "this LanguageDecoder predicts the scale itself (scale_conditioned=False); do not pass `scale`."
            )
        raw = self.mlp(code)
        embedding = F.normalize(raw[..., : self.clip_dim], dim=-1)
        return LanguageOutput(embedding=embedding, scale=torch.sigmoid(raw[..., self.clip_dim :]))


class DinoDecoder(nn.Module):
    """Small MLP from the rendered auxiliary feature to the cached DINO dimension (docs/method.md §5).

    Args:
        in_dim: channels of the rendered auxiliary feature.
        dino_dim: dimension of the cached DINO targets (authors' settings: 16 after PCA).
        hidden_dim: hidden width (one hidden layer).
    """

    def __init__(self, in_dim: int, dino_dim: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.dino_dim = dino_dim
        self.mlp = make_mlp(in_dim, hidden_dim, 1, dino_dim, implementation="torch")

    def forward(self, features: Tensor) -> Tensor:
        """[..., in_dim] -> [..., dino_dim] (not normalised: the targets are PCA coordinates)."""
        _check_last_dim("DinoDecoder", features, self.in_dim)
        return self.mlp(features)
