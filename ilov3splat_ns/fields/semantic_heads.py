"""The semantic heads of Ilov3Splat and their losses at sampled pixels (docs/method.md §3–5).

Per Gaussian: a language code (hash grid at the mean, `LanguageField`), a learnable instance feature and a
learnable DINO feature (both stored with the Gaussians so densification splits, duplicates and prunes them). The
three are concatenated into one feature vector and rasterised together; the rendered map is split back into its
parts, decoded per sampled pixel (language: scale-conditioned MLP to CLIP space; DINO: small MLP) and compared
with the view's cached supervision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, NamedTuple, Optional, Tuple

import torch
from torch import Tensor, nn

from ilov3splat_ns.fields.decoders import DinoDecoder, LanguageDecoder
from ilov3splat_ns.fields.language_field import LanguageField, LanguageFieldConfig
from ilov3splat_ns.losses import dino_loss, instance_contrastive_loss, language_huber_loss


@dataclass
class SemanticLossWeights:
    """Loss weights and shapes of the semantic terms (the model config carries them)."""

    language: float
    instance: float
    dino: float
    huber_delta: float
    margin: float
    neg_weight: float
    reduction: str


class FeatureSlices(NamedTuple):
    """The parts of a rendered (or per-Gaussian) semantic feature vector."""

    language_code: Tensor
    instance: Tensor
    dino: Tensor


class SemanticHeads(nn.Module):
    """Language field, language decoder and DINO decoder.

    Args:
        language_field: config of the per-Gaussian language code.
        clip_dim: D_CLIP of the cached embeddings.
        instance_dim: width of the per-Gaussian instance feature.
        dino_code_dim: width of the per-Gaussian DINO feature.
        dino_dim: width of the cached DINO features.
        decoder_hidden_dim: hidden width of the per-pixel language decoder.
        decoder_hidden_layers: hidden layers of the per-pixel language decoder.
    """

    def __init__(
        self,
        language_field: LanguageFieldConfig,
        clip_dim: int,
        instance_dim: int,
        dino_code_dim: int,
        dino_dim: int,
        decoder_hidden_dim: int,
        decoder_hidden_layers: int,
    ) -> None:
        super().__init__()
        self.language_field = LanguageField(language_field)
        self.language_decoder = LanguageDecoder(
            code_dim=language_field.code_dim,
            clip_dim=clip_dim,
            hidden_dim=decoder_hidden_dim,
            num_hidden_layers=decoder_hidden_layers,
            scale_conditioned=True,
        )
        self.dino_decoder = DinoDecoder(in_dim=dino_code_dim, dino_dim=dino_dim)
        self.widths = (language_field.code_dim, instance_dim, dino_code_dim)

    @property
    def feature_dim(self) -> int:
        """Channels rasterised for the semantic heads."""
        return sum(self.widths)

    def gaussian_features(
        self, means: Tensor, instance: Tensor, dino: Tensor, aabb: Tensor, visible: Optional[Tensor] = None
    ) -> Tensor:
        """[N, feature_dim] per-Gaussian feature vector: language code | instance feature | DINO feature.

        With ``visible`` ([N] bool), the language code is computed only for those Gaussians and the others get
        zeros: a render that never touches them (culled by projection) is unchanged, and so are all gradients.
        """
        if visible is None:
            codes = self.language_field(means, aabb)
        else:
            ids = visible.nonzero().squeeze(1)
            codes = means.new_zeros(means.shape[0], self.widths[0])
            codes = codes.index_copy(0, ids, self.language_field(means[ids], aabb))
        return torch.cat([codes, instance, dino], dim=-1)

    def split(self, features: Tensor) -> FeatureSlices:
        """Split [..., feature_dim] into its three parts."""
        return FeatureSlices(*torch.split(features, list(self.widths), dim=-1))

    def loss_terms(
        self,
        pixel_features: Tensor,
        clip_target: Tensor,
        clip_valid: Tensor,
        mask_ids: Tensor,
        dino_target: Optional[Tensor],
        scale: Tensor,
        weights: SemanticLossWeights,
        num_masks: Optional[int],
        with_instance: bool,
    ) -> Tuple[Tensor, Optional[Tensor], Optional[Tensor]]:
        """Unweighted (language Huber, instance total or None, DINO MSE or None) at P sampled pixels: the decoders
        and losses as one function of tensors (what the model runs through torch.compile on CUDA; `weighted_losses`
        weights them).

        Args:
            pixel_features: [P, feature_dim] rendered features at the pixels.
            clip_target: [P, D_CLIP] hybrid CLIP target.
            clip_valid: [P] bool, pixels that have a CLIP target.
            mask_ids: [P] int64 "whole" mask id per pixel, -1 = none.
            dino_target: [P, D_DINO], or None: no DINO term (the cache has no DINO stage, or its weight is 0).
            scale: [P] tile fraction the targets were taken at (the decoder is conditioned on it).
            weights: loss weights (Huber delta, contrastive margin and reduction).
            num_masks: K of the view (mask ids < K); lets the instance loss run without a GPU sync.
            with_instance: compute the instance term (its ramp factor is above 0).
        """
        parts = self.split(pixel_features)
        language = self.language_decoder(parts.language_code, scale[:, None]).embedding
        language_loss = language_huber_loss(language, clip_target, clip_valid, delta=weights.huber_delta)
        instance_loss = None
        if with_instance:
            instance_loss = instance_contrastive_loss(
                parts.instance, mask_ids, gamma=weights.margin, neg_weight=weights.neg_weight,
                reduction=weights.reduction, num_masks=num_masks,  # type: ignore[arg-type]
            ).total  # fmt: skip
        dino = None
        if dino_target is not None:
            dino = dino_loss(self.dino_decoder(parts.dino), dino_target)
        return language_loss, instance_loss, dino


def weighted_losses(
    language: Tensor,
    instance: Optional[Tensor],
    dino: Optional[Tensor],
    weights: SemanticLossWeights,
    instance_factor: float,
) -> Dict[str, Tensor]:
    """The weighted semantic loss dict from the unweighted terms of `SemanticHeads.loss_terms`."""
    out = {"language_loss": weights.language * language}
    if instance is not None:
        out["instance_loss"] = weights.instance * instance_factor * instance
    if dino is not None:
        out["dino_loss"] = weights.dino * dino
    return out
