"""CLIP through open_clip: the image tower for preprocessing, the text tower for queries, from one loader.

Both towers come from `load_open_clip` with the same weights resolution (`ilov3splat_ns.encoders.weights`): a tag
is looked up in the Hugging Face cache, a file path is used as is, and offline the error is one line naming the
file to place. `EXTRA_ARCHITECTURES` holds models registered by code with random weights only (the tests register
few-layer ones); the user's CLI knows only open_clip's names.
"""

from __future__ import annotations

import os
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn

from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec
from ilov3splat_ns.encoders.weights import MissingWeightsError, one_line, reachable

OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

EXTRA_ARCHITECTURES: Dict[str, Tuple[Callable[[], nn.Module], int]] = {}
"""Model name -> (builder of a randomly initialised open_clip CLIP, embedding dim); random weights only."""


class ClipError(TextEncoderError):
    """A CLIP model or its weights cannot be had (unknown name, bad tag, unreadable file)."""


@dataclass
class ClipImageEncoder:
    """An open_clip image tower with its input size and normalisation."""

    model: nn.Module
    """open_clip model (only encode_image is used)."""
    image_size: int
    """Square input side S in pixels."""
    mean: Tuple[float, float, float]
    """Per-channel normalisation mean (RGB in [0, 1])."""
    std: Tuple[float, float, float]
    """Per-channel normalisation std."""
    embed_dim: int
    """D of the embeddings."""
    device: torch.device
    """Where the model runs."""
    half: bool = False
    """fp16 autocast (CUDA only)."""

    @torch.no_grad()
    def encode(self, images: Tensor) -> Tensor:
        """Unit embeddings [B, D] float32 of images [B, 3, S, S] in [0, 1] (RGB)."""
        if images.shape[0] == 0:
            return torch.zeros(0, self.embed_dim)
        mean = torch.tensor(self.mean, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=self.device).view(1, 3, 1, 1)
        x = (images.to(self.device, torch.float32) - mean) / std
        with torch.autocast(device_type="cuda", dtype=torch.float16, enabled=self.half and self.device.type == "cuda"):
            features = self.model.encode_image(x)
        features = features.float()
        return (features / features.norm(dim=-1, keepdim=True).clamp_min(1e-12)).cpu()


def clip_weights_name(model: str, pretrained: str, random_weights: bool, seed: int) -> str:
    """Identity of the CLIP weights for the clip/pyramid stage config hashes."""
    if random_weights:
        return f"random(seed={seed})"
    return Path(pretrained).name if os.path.sep in pretrained or Path(pretrained).suffix else pretrained


def resolve_clip_weights(model: str, pretrained: str, cache_dir: Optional[Path], download: bool) -> Path:
    """Local checkpoint file of open_clip `model`/`pretrained` (a tag in the HF cache, or a file).

    Raises:
        MissingWeightsError: naming the tag, the cache directory and the flags.
    """
    import open_clip

    if model in EXTRA_ARCHITECTURES:
        raise ClipError(
            f"--clip-model {model} is an architecture registered without weights; use it with --random-weights"
        )
    if model not in open_clip.list_models():
        raise ClipError(
            f"--clip-model {model!r} is not an open_clip model (e.g. ViT-B-16, ViT-L-14; see open_clip.list_models())"
        )
    path = Path(pretrained).expanduser()
    if path.is_file():
        return path
    cfg = open_clip.get_pretrained_cfg(model, pretrained)
    if not cfg:
        if os.path.sep in pretrained or path.suffix:
            raise MissingWeightsError(
                f"open_clip checkpoint not found at {path}: pass an existing file or a tag to --clip-pretrained"
            )
        tags = ", ".join(open_clip.list_pretrained_tags_by_model(model)) or "none"
        raise ClipError(f"--clip-pretrained {pretrained!r} is neither a file nor a tag of {model} (tags: {tags})")
    hub = os.environ.get("HF_HOME", "~/.cache/huggingface")
    where = str(cache_dir) if cache_dir is not None else f"{hub}/hub"
    hint = (
        f"run once with network access (files cached under {where}; set --clip-cache-dir or HF_HOME), or "
        f"download the checkpoint and pass --clip-pretrained /path/to/open_clip_pytorch_model.bin"
    )
    local = _cached_clip_file(cfg, cache_dir)
    if local is not None:
        return local
    if not download:
        raise MissingWeightsError(
            f"open_clip weights {model}/{pretrained} are not in the cache (--no-download): {hint}"
        )
    host = "huggingface.co" if cfg.get("hf_hub") else urllib.parse.urlparse(cfg.get("url", "")).hostname
    if host and not reachable(host):
        # huggingface_hub would retry for ~50 s, logging every attempt, before giving up
        raise MissingWeightsError(
            f"open_clip weights {model}/{pretrained} are not in the cache and {host} cannot be "
            f"reached (offline?): {hint}"
        )
    try:
        target = open_clip.pretrained.download_pretrained(cfg, cache_dir=str(cache_dir) if cache_dir else None)
    except Exception as err:
        raise MissingWeightsError(
            f"open_clip weights {model}/{pretrained} unavailable ({type(err).__name__}: {one_line(err, 100)}): {hint}"
        ) from None
    if not target or not Path(target).is_file():
        raise MissingWeightsError(f"open_clip weights {model}/{pretrained} unavailable: {hint}")
    return Path(target)


def _cached_clip_file(cfg: dict, cache_dir: Optional[Path]) -> Optional[Path]:
    """The checkpoint of an open_clip pretrained config if it is already in the HF / URL cache, without network."""
    if cfg.get("file") and Path(cfg["file"]).is_file():
        return Path(cfg["file"])
    if cfg.get("hf_hub"):
        try:
            from huggingface_hub import try_to_load_from_cache
        except ImportError:
            return None
        repo_id, filename = os.path.split(cfg["hf_hub"])
        names = [filename] if filename else ["open_clip_model.safetensors", "open_clip_pytorch_model.bin"]
        if filename.endswith(".bin"):
            names.insert(0, filename[:-4] + ".safetensors")
        for name in names:
            found = try_to_load_from_cache(repo_id, name, cache_dir=str(cache_dir) if cache_dir else None)
            if isinstance(found, str) and Path(found).is_file():
                return Path(found)
    if cfg.get("url"):
        root = Path(cache_dir) if cache_dir else Path("~/.cache/clip").expanduser()
        candidate = root / os.path.basename(cfg["url"])
        if candidate.is_file():
            return candidate
    return None


def clip_dim_of(model: str) -> int:
    """Embedding dimension of an open_clip model from its config (no weights loaded)."""
    if model in EXTRA_ARCHITECTURES:
        return EXTRA_ARCHITECTURES[model][1]
    import open_clip

    cfg = open_clip.get_model_config(model)
    if not cfg:
        raise ClipError(
            f"--clip-model {model!r} is not an open_clip model (e.g. ViT-B-16; see open_clip.list_models())"
        )
    return int(cfg["embed_dim"])


def build_clip(
    model: str,
    pretrained: str,
    weights_path: Optional[Path],
    random_weights: bool,
    seed: int,
    device: torch.device,
    half: bool = True,
) -> ClipImageEncoder:
    """The open_clip image encoder of `model`, from `weights_path` or random weights seeded by `seed`."""
    clip, cfg, embed_dim = load_open_clip(model, pretrained, weights_path, random_weights, seed, device)
    size = clip.visual.image_size
    size = int(size[0] if isinstance(size, (tuple, list)) else size)
    return ClipImageEncoder(
        model=clip, image_size=size,
        mean=tuple(cfg.get("mean", OPENAI_CLIP_MEAN)), std=tuple(cfg.get("std", OPENAI_CLIP_STD)),
        embed_dim=embed_dim, device=device, half=half,
    )  # fmt: skip


def clip_text_encoder_spec(model: str, pretrained: str, random_weights: bool, seed: int) -> TextEncoderSpec:
    """The spec a producer records for the text tower matching `build_clip(model, pretrained, ...)`'s embeddings:
    the tag when a tag was given (portable), else the absolute checkpoint path; the seed for random weights."""
    if random_weights:
        return TextEncoderSpec.make("clip", clip_dim_of(model), model, pretrained="", random_weights_seed=seed)
    path = Path(pretrained).expanduser()
    return TextEncoderSpec.make("clip", clip_dim_of(model), model,
                                pretrained=str(path.resolve()) if path.is_file() else pretrained,
                                random_weights_seed=None)  # fmt: skip


def clip_spec_settings(spec: TextEncoderSpec) -> Tuple[str, Optional[int]]:
    """(pretrained tag or file, seed of random weights or None) that a clip spec records."""
    pretrained, seed = spec.setting("pretrained", ""), spec.setting("random_weights_seed")
    if not isinstance(pretrained, str):
        raise ClipError(f"{spec.describe()}: 'pretrained' must be a string; rebuild the cache")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise ClipError(f"{spec.describe()}: 'random_weights_seed' must be an integer or null; rebuild the cache")
    return pretrained, seed


def load_open_clip(
    model: str,
    pretrained: str,
    weights_path: Optional[Path],
    random_weights: bool,
    seed: int,
    device: Union[torch.device, str],
) -> Tuple[nn.Module, dict, int]:
    """The open_clip model (eval, on device), its pretrained config (normalisation) and its embedding dim."""
    import open_clip

    torch.manual_seed(seed)
    if model in EXTRA_ARCHITECTURES:
        if not random_weights:
            raise ClipError(f"--clip-model {model} exists with --random-weights only")
        build, embed_dim = EXTRA_ARCHITECTURES[model]
        return build().eval().to(device), {}, embed_dim
    embed_dim = clip_dim_of(model)  # also rejects a name that is no open_clip model
    tag_cfg = open_clip.get_pretrained_cfg(model, pretrained) or {}
    try:
        # A file path hides the tag from open_clip, so pass on what the tag implies (OpenAI weights: QuickGELU).
        clip = open_clip.create_model(model, pretrained=None if random_weights else str(weights_path),
                                      force_quick_gelu=bool(tag_cfg.get("quick_gelu", False)))  # fmt: skip
    except Exception as err:
        raise ClipError(f"--clip-pretrained: cannot load {weights_path} into {model} "
                        f"({type(err).__name__}: {one_line(err, 120)})") from None  # fmt: skip
    return clip.eval().to(device), ({} if random_weights else tag_cfg), embed_dim


class ClipTextEncoder:
    """open_clip's text tower, for the model and weights a cache's embeddings came from.

    Args:
        model: the open_clip model (its text tower is used).
        tokenizer: open_clip's tokenizer of that model.
        embed_dim: D of the embeddings.
        device: where the text tower runs.
    """

    def __init__(self, model: nn.Module, tokenizer, embed_dim: int, device: Union[torch.device, str]) -> None:
        self.model = model
        self.tokenizer = tokenizer
        self._dim = int(embed_dim)
        self.device = torch.device(device)

    @classmethod
    def from_spec(
        cls, spec: TextEncoderSpec, device: Union[torch.device, str] = "cpu", weights: Optional[str] = None
    ) -> "ClipTextEncoder":
        """The text tower a cache's spec names; `weights` (a local file) overrides its pretrained tag."""
        import open_clip

        pretrained, seed = clip_spec_settings(spec)
        random_weights = seed is not None and weights is None
        path = None if random_weights else resolve_clip_weights(spec.model, weights or pretrained, None, True)
        model, _, dim = load_open_clip(spec.model, pretrained, path, random_weights, seed or 0, device)
        tokenizer = open_clip.get_tokenizer(spec.model if spec.model not in EXTRA_ARCHITECTURES else "ViT-B-16")
        return cls(model, tokenizer, dim, device)

    @property
    def embedding_dim(self) -> int:
        return self._dim

    @torch.no_grad()
    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        """Unit embeddings [Q, D] float32 of Q strings."""
        if isinstance(texts, str):
            texts = [texts]
        if len(texts) == 0:
            return torch.zeros(0, self._dim)
        features = self.model.encode_text(self.tokenizer(list(texts)).to(self.device)).float()
        return (features / features.norm(dim=-1, keepdim=True).clamp_min(1e-12)).cpu()
