"""Producers of the semantic cache: `ilov3splat-preprocess` (SAM "whole" masks, CLIP embeddings of the mask crops
and of a multi-scale tile pyramid, DINOv2 features reduced by PCA; docs/method.md §1) and the SYNTHETIC oracle
(`ilov3splat-oracle-cache`, from a scene's instance ground truth).

Both write SCENE/<cache>/ (layout: `ilov3splat_ns.formats.cache_layout`, docs/cache_layout.md) through the one
writer entry `ilov3splat_ns.formats.cache_writer.open_cache_writer`; see
docs/preprocessing.md for usage, weights and timings.
"""
