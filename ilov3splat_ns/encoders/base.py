"""The text-encoder protocol and the spec that names one.

A producer that writes language targets knows which text encoder matches them (the CLIP model and weights it
embedded crops with, or the oracle's hashing scheme); it records a `TextEncoderSpec` in the cache manifest. The data
manager hands that record to the model, the model keeps it in every checkpoint, and queries, evaluation and the
viewer build their encoder from it with `encoders.registry.build_text_encoder`: no consumer re-guesses a default.

The spec knows no encoder kind: `kind` names an entry of the registry (`encoders/registry.py`), and `settings` holds
what that kind records (CLIP: the pretrained tag and the seed of random weights; the oracle: its seed and
categories), which the kind's own class reads and checks. A new encoder adds a module and a registry entry; nothing
here changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Sequence, runtime_checkable

import torch
from typing_extensions import Protocol

from ilov3splat_ns.errors import Ilov3SplatError


class TextEncoderError(Ilov3SplatError):
    """The text encoder cannot be built (unknown kind or model, weights missing offline, a malformed spec)."""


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


def _frozen(value: Any) -> Any:
    """JSON lists as tuples, so settings compare equal however they were made (read back or built)."""
    return tuple(_frozen(v) for v in value) if isinstance(value, (list, tuple)) else value


@dataclass(frozen=True)
class TextEncoderSpec:
    """Identity of the text encoder that matches a cache's language targets (recorded in its manifest)."""

    kind: str
    """The registry entry that builds it: "clip" (open_clip's text tower), "oracle" (synthetic caches), ..."""
    dim: int
    """D of the embeddings (the cache's clip_dim)."""
    model: str = ""
    """clip: open_clip model name (e.g. ViT-B-16); oracle: the embedding scheme."""
    settings: Mapping[str, Any] = field(default_factory=dict, hash=False)
    """What the kind records besides its model (JSON values; read and checked by the kind's class)."""

    @classmethod
    def make(cls, kind: str, dim: int, model: str = "", **settings: Any) -> "TextEncoderSpec":
        """A spec with its settings given by name, e.g. make("clip", 512, "ViT-B-16", pretrained="openai")."""
        return cls(kind, int(dim), model, {name: _frozen(value) for name, value in settings.items()})

    def setting(self, name: str, default: Any = None) -> Any:
        return self.settings.get(name, default)

    def to_json(self) -> Dict[str, Any]:
        data: Dict[str, Any] = {"kind": self.kind, "dim": self.dim, "model": self.model}
        for name, value in self.settings.items():
            data[name] = list(value) if isinstance(value, tuple) else value
        return data

    @classmethod
    def from_json(cls, data: Any, where: str) -> "TextEncoderSpec":
        """Parse a manifest / checkpoint record; `where` names its file in the error. The kind's own settings are
        checked when the encoder is built."""
        if not isinstance(data, Mapping) or not isinstance(data.get("kind"), str) or not data["kind"]:
            raise TextEncoderError(f"{where}: 'text_encoder' must be an object with a 'kind' (e.g. \"clip\")")
        dim = data.get("dim")
        if not isinstance(dim, int) or isinstance(dim, bool) or dim <= 0:
            raise TextEncoderError(f"{where}: text_encoder 'dim' must be a positive integer")
        settings = {k: v for k, v in data.items() if k not in ("kind", "dim", "model")}
        return cls.make(data["kind"], dim, str(data.get("model", "")), **settings)

    def describe(self) -> str:
        """One line for logs: e.g. "clip text encoder ViT-B-16 (512-d, pretrained laion2b_s34b_b88k)"."""
        parts = [f"{self.dim}-d"]
        for name, value in self.settings.items():
            if isinstance(value, tuple):
                parts.append(f"{len(value)} {name.replace('_', ' ')}")
            elif value is not None and value != "":
                parts.append(f"{name.replace('_', ' ')} {value}")
        return f"{self.kind} text encoder {self.model} ({', '.join(parts)})"
