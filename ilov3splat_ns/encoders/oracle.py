"""The oracle text encoder of SYNTHETIC caches: category names map to seeded pseudo-language embeddings.

The oracle cache producer (`ilov3splat_ns.preprocess.oracle`) writes `category_embedding(name)` for every ground-truth
category; `OracleTextEncoder` maps a query to the same vectors, so queries on synthetic scenes can be answered
exactly. Its identity (scheme, seed, categories, dimension) is recorded in the cache manifest's `text_encoder`.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np
import torch

ORACLE_SCHEME = "oracle-category-hash-v1"
"""Name of the embedding scheme, recorded in the cache's text-encoder spec."""


def normalize_category(name: str) -> str:
    """Canonical form of a category name / query: lower case, single spaces."""
    return " ".join(str(name).strip().lower().split())


def hashed_gaussian(namespace: str, key: str, dim: int, seed: int) -> np.ndarray:
    """A float64 standard normal vector [dim] determined by (namespace, key, seed) only (sha256, not hash())."""
    digest = hashlib.sha256(f"ilov3splat-oracle/{namespace}/{seed}/{key}".encode("utf8")).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little")).standard_normal(dim)


def category_embedding(name: str, dim: int = 512, seed: int = 0) -> np.ndarray:
    """Unit pseudo-language embedding [dim] float32 of a category name (independent of the other categories)."""
    vector = hashed_gaussian("category", normalize_category(name), dim, seed)
    return (vector / np.linalg.norm(vector)).astype(np.float32)


class OracleTextEncoder:
    """Text encoder of oracle caches: a category name gives exactly its cached embedding.

    Any other string gets a deterministic embedding orthogonal to every category's (when D exceeds the number
    of categories), so canonical negatives ("object", "stuff", ...) and unknown words are far from all objects.

    Args:
        categories: the scene's category names.
        embedding_dim: D (the cache's clip_dim).
        seed: the cache's seed.
    """

    def __init__(self, categories: Sequence[str], embedding_dim: int = 512, seed: int = 0):
        self._dim = int(embedding_dim)
        self.seed = int(seed)
        self.categories = sorted({normalize_category(c) for c in categories})
        self._known = {c: category_embedding(c, self._dim, self.seed) for c in self.categories}
        basis = np.stack(list(self._known.values()), axis=1) if self._known else np.zeros((self._dim, 0))
        # Orthonormal basis of the categories' span, to project unknown strings out of it.
        self._basis = np.linalg.qr(basis)[0] if basis.shape[1] < self._dim else None

    @property
    def embedding_dim(self) -> int:
        return self._dim

    def embed(self, text: str) -> np.ndarray:
        """Unit embedding [D] float32 of one string."""
        key = normalize_category(text)
        if key in self._known:
            return self._known[key]
        vector = hashed_gaussian("unknown", key, self._dim, self.seed)
        if self._basis is not None:
            vector = vector - self._basis @ (self._basis.T @ vector)
        return (vector / np.linalg.norm(vector)).astype(np.float32)

    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        """Unit embeddings [Q, D] float32 of Q strings."""
        if isinstance(texts, str):
            texts = [texts]
        if len(texts) == 0:
            return torch.zeros(0, self._dim)
        return torch.from_numpy(np.stack([self.embed(t) for t in texts]))
