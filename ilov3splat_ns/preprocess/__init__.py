"""Producers of the semantic cache: `ilov3splat-preprocess` (SAM "whole" masks, CLIP embeddings of the mask crops
and of a multi-scale tile pyramid, DINOv2 features reduced by PCA; docs/method.md §1) and the SYNTHETIC oracle
(`ilov3splat-oracle-cache`, from a scene's instance ground truth).

Both write SCENE/<cache>/ in the layout of `ilov3splat_ns.formats.cache` (docs/cache_layout.md); see
docs/preprocessing.md for usage, weights and timings.
"""
