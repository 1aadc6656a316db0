"""The text-encoder protocol and the spec that names one.

A producer that writes language targets knows which text encoder matches them (the CLIP model and weights it
embedded crops with, or the oracle's hashing scheme); it records a `TextEncoderSpec` in the cache manifest. The data
manager hands that record to the model, the model keeps it in every checkpoint, and queries, evaluation and the
viewer build their encoder from it with `build_text_encoder`: no consumer re-guesses a default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Literal, Mapping, Optional, Sequence, Tuple, Union, runtime_checkable

import torch
from typing_extensions import Protocol

from ilov3splat_ns.errors import Ilov3SplatError

TextEncoderKind = Literal["clip", "oracle"]


class TextEncoderError(Ilov3SplatError):
    """The text encoder cannot be built (unknown model, weights missing offline, a malformed spec)."""


@runtime_checkable
class TextEncoder(Protocol):
    """What turns query strings into embeddings comparable with the cache's language targets."""

    @property
    def embedding_dim(self) -> int:
        """D, the dimension of the returned embeddings (the cache's clip_dim)."""
        ...

    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        """Unit-normalised float32 embeddings [Q, D] of Q strings."""
        ...


@dataclass(frozen=True)
class TextEncoderSpec:
    """Identity of the text encoder that matches a cache's language targets (recorded in its manifest)."""

    kind: TextEncoderKind
    """"clip" (open_clip's text tower) or "oracle" (hashed category embeddings of synthetic caches)."""
    dim: int
    """D of the embeddings (the cache's clip_dim)."""
    model: str = ""
    """clip: open_clip model name (e.g. ViT-B-16); oracle: the embedding scheme."""
    pretrained: str = ""
    """clip: open_clip pretrained tag or checkpoint file the producer loaded; empty with random weights."""
    random_weights_seed: Optional[int] = None
    """clip: the seed of randomly initialised weights (tests and benchmarks only); None for real weights."""
    seed: int = 0
    """oracle: seed of the category embeddings."""
    categories: Tuple[str, ...] = ()
    """oracle: the scene's category names."""

    def to_json(self) -> Dict[str, Any]:
        data: Dict[str, Any] = {"kind": self.kind, "dim": self.dim, "model": self.model}
        if self.kind == "clip":
            data.update(pretrained=self.pretrained, random_weights_seed=self.random_weights_seed)
        else:
            data.update(seed=self.seed, categories=list(self.categories))
        return data

    @classmethod
    def from_json(cls, data: Any, where: str) -> "TextEncoderSpec":
        """Parse a manifest / checkpoint record; `where` names its file in the error."""
        if not isinstance(data, Mapping) or data.get("kind") not in ("clip", "oracle"):
            raise TextEncoderError(f'{where}: \'text_encoder\' must be an object with kind "clip" or "oracle"')
        dim = data.get("dim")
        if not isinstance(dim, int) or dim <= 0:
            raise TextEncoderError(f"{where}: text_encoder 'dim' must be a positive integer")
        if data["kind"] == "clip":
            seed = data.get("random_weights_seed")
            if seed is not None and not isinstance(seed, int):
                raise TextEncoderError(f"{where}: text_encoder 'random_weights_seed' must be an integer or null")
            return cls("clip", dim, str(data.get("model", "")), str(data.get("pretrained", "")), seed)
        categories = data.get("categories", [])
        if not isinstance(categories, list) or not all(isinstance(c, str) for c in categories):
            raise TextEncoderError(f"{where}: text_encoder 'categories' must be a list of strings")
        return cls("oracle", dim, str(data.get("model", "")), seed=int(data.get("seed", 0)),
                   categories=tuple(categories))  # fmt: skip

    def describe(self) -> str:
        """One line for logs: e.g. "CLIP ViT-B-16/laion2b_s34b_b88k (512-d)"."""
        if self.kind == "oracle":
            return f"SYNTHETIC oracle encoder {self.model} ({len(self.categories)} categories, {self.dim}-d)"
        weights = f"random weights seed {self.random_weights_seed}" if self.random_weights_seed is not None else (
            self.pretrained)  # fmt: skip
        return f"CLIP {self.model}/{weights} ({self.dim}-d)"


def build_text_encoder(
    spec: TextEncoderSpec, device: Union[torch.device, str] = "cpu", weights: Optional[str] = None
) -> TextEncoder:
    """The text encoder a spec names.

    Args:
        spec: from the cache manifest or the run's checkpoint.
        device: where a CLIP text tower runs.
        weights: a local checkpoint file overriding the spec's pretrained tag (same model), e.g. offline.
    """
    if spec.kind == "oracle":
        from ilov3splat_ns.encoders.oracle import OracleTextEncoder

        return OracleTextEncoder(spec.categories, spec.dim, spec.seed)
    from ilov3splat_ns.encoders.clip import ClipTextEncoder

    encoder = ClipTextEncoder.from_spec(spec, device, weights)
    if encoder.embedding_dim != spec.dim:
        raise TextEncoderError(f"text encoder {spec.describe()} embeds in {encoder.embedding_dim} dimensions, the "
                               f"record says {spec.dim}; rebuild the cache")  # fmt: skip
    return encoder
