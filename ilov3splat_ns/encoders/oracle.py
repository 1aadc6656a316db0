"""The oracle text encoder of SYNTHETIC caches: category names map to seeded pseudo-language embeddings.

The oracle cache producer (`ilov3splat_ns.preprocess.oracle`) writes `category_embedding(name)` for every ground-truth
category; `OracleTextEncoder` maps a category name to exactly that vector, so queries on synthetic scenes can be
answered exactly. Its identity (scheme, seed, categories, dimension) is recorded in the cache manifest's
`text_encoder`.

Any other text is embedded compositionally, a stand-in for CLIP's open vocabulary on synthetic scenes only: its words
(articles dropped, plurals and known synonyms folded onto one concept: "sphere" -> ball, "cube" -> box, "table" ->
the background the table is in oracle caches) are hashed to vectors and summed (colours weigh 0.6, other words 1)
into a concept vector; its cosine `s` with each category's concept vector, where s >= 0.3, becomes its cosine with
that category's embedding, and the rest of the unit vector points away from every category. So "ball" lies at
cosine 0.86 to "red ball" and near 0 to "blue box"; "tabletop" is "background"; "a banana" shares no word with any
category and is orthogonal to all of them (it finds nothing).

Generic words ("object", "things", "stuff", "texture", "item": LERF's canonical negatives) are like every object a
little, as CLIP's are: their embedding is GENERIC_WEIGHT times the normalised mean of the category embeddings plus
an orthogonal remainder. Without this the negatives would be orthogonal to the whole scene, and LERF's relevancy
sigmoid((q·φ - n·φ)/0.1) would saturate near 1 for any embedding with cosine >= 0.3 to the query: a small yellow
cone whose decoded embedding holds a quarter "table" (its tiles contain table) would score 0.94 for "table", as
high as the table's 1.0 under the relative threshold. With the generic negatives it scores ~0.1 and the table ~1.
"""

from __future__ import annotations

import hashlib
import re
from typing import Dict, List, Sequence

import numpy as np
import torch

from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec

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


GENERIC_CONCEPT = "generic"
"""The concept of generic words (LERF's canonical negatives), which are a little like every category."""

CONCEPT_SYNONYMS: Dict[str, str] = {
    **dict.fromkeys(("ball", "sphere", "orb", "globe"), "ball"),
    **dict.fromkeys(("box", "cube", "block", "crate", "cuboid", "brick"), "box"),
    **dict.fromkeys(("cylinder", "can", "tube", "tin", "column", "pillar"), "cylinder"),
    **dict.fromkeys(("cone",), "cone"),
    # Oracle caches label the visible background "background": in the table-top scenes that is the table.
    **dict.fromkeys(("background", "table", "tabletop", "desk", "surface"), "table"),
    **dict.fromkeys(("red", "crimson", "scarlet"), "red"),
    **dict.fromkeys(("blue", "navy"), "blue"),
    **dict.fromkeys(("green",), "green"),
    **dict.fromkeys(("yellow", "golden"), "yellow"),
    **dict.fromkeys(("purple", "violet"), "purple"),
    **dict.fromkeys(("white",), "white"),
    **dict.fromkeys(("object", "thing", "stuff", "texture", "item"), GENERIC_CONCEPT),
}
"""Known words -> their concept. Words not listed are concepts of their own (any category's words count)."""

COLOUR_CONCEPTS = frozenset(("red", "blue", "green", "yellow", "purple", "white"))
"""Concepts weighted COLOUR_WEIGHT: the object matters more than its colour ("ball" is nearer "red ball" than "red")."""

GENERIC_WEIGHT = 0.8
"""Cosine of a generic text's embedding with the normalised mean of the category embeddings (module docstring): a
pure category embedding then sits at cosine 0.8 / sqrt(K) to the generic texts, below its 1.0 to its own name."""

COLOUR_WEIGHT = 0.6
STOP_WORDS = frozenset(("a", "an", "the", "of", "some", "this", "that", "with", "on", "in", "and"))
MIN_SIMILARITY = 0.3
"""Concept cosines below this count as unrelated."""
CONCEPT_DIM = 4096
"""Dimension of the hashed word vectors, whatever D is: random unit vectors have |cos| ~ 1/sqrt(4096) = 0.016, so
unrelated words stay far below MIN_SIMILARITY even for a 32-d cache."""

_COMPOUNDS = {("table", "top"): "tabletop"}


def text_concepts(text: str) -> Dict[str, float]:
    """The weighted concepts of a text: {"red": 0.6, "ball": 1.0} for "Two red balls" (number words kept)."""
    words = [w for w in re.findall(r"[a-z0-9]+", str(text).lower()) if w not in STOP_WORDS]
    merged: List[str] = []
    for word in words:
        if merged and (merged[-1], word) in _COMPOUNDS:
            merged[-1] = _COMPOUNDS[(merged[-1], word)]
        else:
            merged.append(word)
    concepts: Dict[str, float] = {}
    for word in merged:
        for candidate in (word, word[:-1] if word.endswith("s") else None, word[:-2] if word.endswith("es") else None):
            if candidate and candidate in CONCEPT_SYNONYMS:
                word = CONCEPT_SYNONYMS[candidate]
                break
        concepts[word] = COLOUR_WEIGHT if word in COLOUR_CONCEPTS else 1.0
    return concepts


def concept_vector(text: str, seed: int = 0) -> np.ndarray:
    """Unit float64 vector [CONCEPT_DIM]: the weighted sum of the text's hashed concept vectors (zeros for no
    words)."""
    vector = np.zeros(CONCEPT_DIM)
    for concept, weight in text_concepts(text).items():
        vector += weight * hashed_gaussian("word", concept, CONCEPT_DIM, seed)
    norm = np.linalg.norm(vector)
    return vector / norm if norm > 0 else vector


class OracleTextEncoder:
    """Text encoder of oracle caches: a category name gives exactly its cached embedding, other text a
    compositional one (module docstring).

    Text sharing no concept with any category (unknown words) gets a deterministic embedding orthogonal to every
    category's (when D exceeds the number of categories), so it is far from all objects; generic words (the
    canonical negatives "object", "stuff", ...) lie at cosine GENERIC_WEIGHT / sqrt(K) to each of the K categories.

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
        mean = basis.sum(axis=1) if self._known else np.zeros(self._dim)
        self._generic = mean / np.linalg.norm(mean) if np.linalg.norm(mean) > 0 else None
        self._concepts = np.stack([concept_vector(c, self.seed) for c in self.categories], axis=0) if (
            self.categories) else np.zeros((0, CONCEPT_DIM))  # fmt: skip

    @classmethod
    def from_spec(cls, spec: TextEncoderSpec, device: object = None, weights: object = None) -> "OracleTextEncoder":
        """The encoder an oracle cache's spec names (`device` and `weights` do not apply: it has no model)."""
        seed, categories = spec.setting("seed", 0), spec.setting("categories", ())
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise TextEncoderError(f"{spec.describe()}: 'seed' must be an integer; rebuild the cache")
        if not isinstance(categories, tuple) or not all(isinstance(c, str) for c in categories):
            raise TextEncoderError(f"{spec.describe()}: 'categories' must be a list of strings; rebuild the cache")
        return cls(categories, spec.dim, seed)

    @property
    def embedding_dim(self) -> int:
        return self._dim

    def category_similarities(self, text: str) -> Dict[str, float]:
        """Concept cosine of `text` with each category, those >= MIN_SIMILARITY only."""
        scores = self._concepts @ concept_vector(text, self.seed)
        return {c: float(s) for c, s in zip(self.categories, scores) if s >= MIN_SIMILARITY}

    def embed(self, text: str) -> np.ndarray:
        """Unit embedding [D] float32 of one string."""
        key = normalize_category(text)
        if key in self._known:
            return self._known[key]
        vector = hashed_gaussian("unknown", key, self._dim, self.seed)
        if self._basis is not None:
            vector = vector - self._basis @ (self._basis.T @ vector)
        vector = vector / np.linalg.norm(vector)
        if self._generic is not None and set(text_concepts(key)) == {GENERIC_CONCEPT}:
            # "object", "things", ...: a little like every category (module docstring).
            vector = GENERIC_WEIGHT * self._generic + np.sqrt(1.0 - GENERIC_WEIGHT**2) * vector
            return (vector / np.linalg.norm(vector)).astype(np.float32)
        related = self.category_similarities(key)
        if related:
            # Cosine s with each related category's embedding; the remainder of the unit norm stays orthogonal.
            mixed = sum(s * self._known[c].astype(np.float64) for c, s in related.items())
            vector = mixed + np.sqrt(max(0.0, 1.0 - float(mixed @ mixed))) * vector
        return (vector / np.linalg.norm(vector)).astype(np.float32)

    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        """Unit embeddings [Q, D] float32 of Q strings."""
        if isinstance(texts, str):
            texts = [texts]
        if len(texts) == 0:
            return torch.zeros(0, self._dim)
        return torch.from_numpy(np.stack([self.embed(t) for t in texts]))


def oracle_text_encoder_spec(categories: Sequence[str], dim: int, seed: int = 0) -> TextEncoderSpec:
    """The spec an oracle cache records: the scheme, seed and the scene's categories."""
    return TextEncoderSpec.make("oracle", dim, ORACLE_SCHEME, seed=int(seed), categories=tuple(categories))
