"""Formats: the semantic cache, the LangSplat reader, the instance ground truth and saved clusterings.

Producers (preprocessing, the oracle, the synthetic generator, clustering) write them; training, queries and
evaluation only read them. Nothing here imports nerfstudio or the producers."""
