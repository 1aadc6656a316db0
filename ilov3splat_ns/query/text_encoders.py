"""Text encoders for queries: open_clip's text tower, or the oracle encoder of synthetic (ground-truth) caches.

Both follow `ilov3splat_ns.data.caches.TextEncoder`: `embedding_dim` and `encode_text(texts) -> [Q, D]` unit rows.
The run's semantic cache says which one matches its training targets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional, Sequence

import torch

from ilov3splat_ns.data.caches import CacheError, SemanticCache, TextEncoder
from ilov3splat_ns.data.oracle import ORACLE_PRODUCER, OracleTextEncoder


class TextEncoderError(ValueError):
    """The text encoder cannot be built (unknown model, missing weights offline)."""


class ClipTextEncoder:
    """open_clip's text tower.

    Args:
        model: open_clip model name (the one the cache's image embeddings came from).
        pretrained: open_clip pretrained tag or a local checkpoint file.
        device: where the text tower runs.
    """

    def __init__(self, model: str, pretrained: str, device: torch.device | str = "cpu") -> None:
        import open_clip

        if model not in open_clip.list_models():
            raise TextEncoderError(f"--clip-model {model!r} is not an open_clip model (see open_clip.list_models())")
        try:
            self.model = open_clip.create_model(model, pretrained=pretrained, device=device).eval()
        except Exception as err:  # offline hub, missing file: one line, not a traceback
            raise TextEncoderError(
                f"cannot load CLIP weights {model}/{pretrained} ({type(err).__name__}); download them once with "
                f"network, or pass --clip-pretrained /path/to/open_clip_model.bin (cache dir: $HF_HOME)"
            ) from None
        self.tokenizer = open_clip.get_tokenizer(model)
        self.device = torch.device(device)
        self._dim = int(open_clip.get_model_config(model)["embed_dim"])

    @property
    def embedding_dim(self) -> int:
        return self._dim

    @torch.no_grad()
    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        features = self.model.encode_text(self.tokenizer(list(texts)).to(self.device)).float()
        return features / features.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def text_encoder_for_scene(
    scene_dir: Path,
    choice: Literal["auto", "oracle", "clip"] = "auto",
    clip_model: Optional[str] = None,
    clip_pretrained: Optional[str] = None,
    device: torch.device | str = "cpu",
) -> TextEncoder:
    """The text encoder matching the scene's semantic cache (oracle for synthetic oracle caches, else CLIP)."""
    producer = None
    try:
        producer = SemanticCache.open(scene_dir).producer
    except CacheError:
        pass
    if choice == "oracle" or (choice == "auto" and producer == ORACLE_PRODUCER):
        return OracleTextEncoder.from_cache(scene_dir)
    return ClipTextEncoder(clip_model or "ViT-B-16", clip_pretrained or "laion2b_s34b_b88k", device)
