"""Semantic cache of a scene from foundation models (METHOD.md §1): SAM "whole" masks, CLIP embeddings of the
mask crops and of a multi-scale tile pyramid, DINOv2 features reduced by PCA.

    ilov3splat-preprocess --data SCENE [options]

writes SCENE/ilov3splat_cache/ in the layout of docs/cache_layout.md (producer "preprocess"); see
docs/preprocessing.md for usage, weights and timings.
"""

from ilov3splat_ns.preprocess.cli import PreprocessConfig, PreprocessReport, entrypoint, preprocess_scene
from ilov3splat_ns.preprocess.models import MissingWeightsError, PreprocessError

__all__ = [
    "MissingWeightsError",
    "PreprocessConfig",
    "PreprocessError",
    "PreprocessReport",
    "entrypoint",
    "preprocess_scene",
]
