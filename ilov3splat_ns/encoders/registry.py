"""Which class builds each kind of text encoder.

A kind is one entry here (or one entry point of group `ilov3splat_ns.text_encoders` in another package's
metadata, as nerfstudio finds method plugins), naming a class that has `from_spec(spec, device, weights)`. Classes
are imported only when a spec of their kind is built, so reading a cache or a checkpoint loads no encoder module.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Dict, Optional, Union

import torch

from ilov3splat_ns.encoders.base import TextEncoder, TextEncoderError, TextEncoderSpec

TEXT_ENCODERS: Dict[str, str] = {
    "clip": "ilov3splat_ns.encoders.clip:ClipTextEncoder",
    "oracle": "ilov3splat_ns.encoders.oracle:OracleTextEncoder",
}
"""kind -> "module:Class" of the class that builds it."""

ENTRY_POINT_GROUP = "ilov3splat_ns.text_encoders"


def registered_kinds() -> Dict[str, str]:
    """Every kind: this package's and those other installed packages declare (theirs cannot replace ours)."""
    kinds = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    kinds.update(TEXT_ENCODERS)
    return kinds


def text_encoder_class(kind: str) -> type:
    """The class registered for `kind`."""
    kinds = registered_kinds()
    if kind not in kinds:
        raise TextEncoderError(f"unknown text encoder kind {kind!r} (known: {', '.join(sorted(kinds))}); install "
                               f"the package that provides it or rebuild the cache")  # fmt: skip
    module, _, name = kinds[kind].partition(":")
    return getattr(importlib.import_module(module), name)


def build_text_encoder(
    spec: TextEncoderSpec, device: Union[torch.device, str] = "cpu", weights: Optional[str] = None
) -> TextEncoder:
    """The text encoder a spec names.

    Args:
        spec: from the cache manifest or the run's checkpoint.
        device: where a model-based encoder (a CLIP text tower) runs.
        weights: a local checkpoint file overriding the spec's recorded weights (same model), e.g. offline.
    """
    encoder = text_encoder_class(spec.kind).from_spec(spec, device, weights)
    if encoder.embedding_dim != spec.dim:
        raise TextEncoderError(f"{spec.describe()} embeds in {encoder.embedding_dim} dimensions, the record says "
                               f"{spec.dim}; rebuild the cache")  # fmt: skip
    return encoder
