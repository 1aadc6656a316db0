"""Loading SAM, CLIP and DINOv2 for preprocessing, offline-friendly, with one-line errors for missing weights.

Where weights are looked for (docs/preprocessing.md):

- SAM / MobileSAM: `--sam-checkpoint PATH|URL`, else the official file name in `$TORCH_HOME/hub/checkpoints/`
  (`torch.hub.get_dir()/checkpoints`), downloaded there from the official URL when absent and `--download`.
- CLIP (open_clip): `--clip-pretrained` is a tag (`laion2b_s34b_b88k`, looked up in the Hugging Face cache,
  `$HF_HOME/hub` or `--clip-cache-dir`) or a checkpoint file path.
- DINOv2: `--dino-weights PATH`, else `$TORCH_HOME/hub/checkpoints/dinov2_vits14_pretrain.pth` (the file
  torch.hub's DINOv2 entry point downloads); the model code is timm's VisionTransformer (any timm version) or,
  with `--dino-hub-dir`, a local clone of facebookresearch/dinov2 loaded through torch.hub.

`random_weights=True` builds every model randomly initialised from a seed, without touching any file or the
network: FOR TESTS AND TIMING ONLY (the outputs mean nothing). The model name "tiny-test" gives a few-layer model
of the same family, a test-only architecture with no pretrained weights at all.
"""

from __future__ import annotations

import math
import os
import socket
import urllib.parse
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

TEST_MODEL = "tiny-test"
"""Model name of the few-layer, test-only architectures (SAM, CLIP, DINO); they exist with random weights only."""

SAM_CHECKPOINTS = {
    "vit_h": ("sam_vit_h_4b8939.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth"),
    "vit_l": ("sam_vit_l_0b3195.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth"),
    "vit_b": ("sam_vit_b_01ec64.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth"),
    "mobile_sam": ("mobile_sam.pt", "https://github.com/ChaoningZhang/MobileSAM/raw/master/weights/mobile_sam.pt"),
}
"""SAM model type -> (official checkpoint file name, download URL)."""

TEST_CLIP_DIM = 64
"""Embedding dimension of the test-only CLIP."""

DINO_ARCHS = {
    "dinov2_vits14": dict(embed_dim=384, depth=12, num_heads=6),
    "dinov2_vitb14": dict(embed_dim=768, depth=12, num_heads=12),
    "dinov2_vitl14": dict(embed_dim=1024, depth=24, num_heads=16),
}
"""DINOv2 hub names -> ViT shape (patch 14, 518 px pretraining resolution, LayerScale)."""
DINO_PATCH_SIZE = 14
DINO_URL = "https://dl.fbaipublicfiles.com/dinov2/{name}/{name}_pretrain.pth"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class PreprocessError(ValueError):
    """Bad preprocessing input or setting; the message is one line naming the file/flag and the fix."""


class MissingWeightsError(PreprocessError, FileNotFoundError):
    """Model weights are not available locally (and could not be downloaded)."""


def resolve_device(device: str) -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise PreprocessError("--device cuda: no CUDA device is available; use --device cpu (slow) or auto")
    if device not in ("cpu", "cuda"):
        raise PreprocessError(f"--device {device!r}: use auto, cuda or cpu")
    return torch.device(device)


def checkpoint_dir() -> Path:
    """Where torch.hub keeps downloaded checkpoints: $TORCH_HOME/hub/checkpoints (default ~/.cache/torch/...)."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def _is_url(value: str) -> bool:
    return value.startswith(("http://", "https://"))


def weights_name(source: Optional[Union[str, Path]], default_name: str) -> str:
    """What identifies a weights file in the stage config hash: its file name (moving the file changes nothing)."""
    if source is None:
        return default_name
    return Path(str(source).split("?")[0]).name if _is_url(str(source)) else Path(source).name


def resolve_weights_file(
    what: str,
    flag: str,
    source: Optional[Union[str, Path]],
    default_name: str,
    default_url: Optional[str],
    download: bool,
) -> Path:
    """Local path of a checkpoint: an explicit file, a URL's cached download, or the default file name.

    Args:
        what: human name for messages ("SAM vit_h checkpoint").
        flag: the CLI flag that sets `source` ("--sam-checkpoint").
        source: a file path, a URL, or None (the default file in checkpoint_dir()).
        default_name: file name of the default checkpoint.
        default_url: where the default is downloaded from (None: no download).
        download: whether a missing file may be downloaded.

    Raises:
        MissingWeightsError: with the expected path, the URL and the flag.
    """
    if source is not None and not _is_url(str(source)):
        path = Path(source).expanduser()
        if not path.is_file():
            raise MissingWeightsError(f"{what} not found at {path}: pass an existing file to {flag}")
        return path
    url = str(source) if source is not None else default_url
    name = weights_name(source, default_name)
    path = checkpoint_dir() / name
    if path.is_file():
        return path
    hint = (f"download {url} to {path} (TORCH_HOME={os.environ.get('TORCH_HOME', '~/.cache/torch')}) or pass "
            f"{flag} PATH") if url else f"put it at {path} or pass {flag} PATH"
    if not download or url is None:
        raise MissingWeightsError(f"{what} not found at {path}" + (" (--no-download)" if url and not download else "")
                                  + f": {hint}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.hub.download_url_to_file(url, str(path), progress=True)
    except Exception as err:  # offline, proxy, HTTP error: all the same to the user
        raise MissingWeightsError(f"{what} not found at {path} and its download failed ({type(err).__name__}: "
                                  f"{_one_line(err)}): {hint}") from None
    return path


def _one_line(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _load_state_dict(path: Path, what: str, flag: str) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise PreprocessError(f"{path}: cannot read the {what} ({type(err).__name__}: {_one_line(err)}); "
                              f"re-download it or pass another file to {flag}") from None
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise PreprocessError(f"{path}: not a state dict ({type(state).__name__}); pass a {what} to {flag}")
    return state


def _load_into(model: nn.Module, state: dict, path: Path, what: str, flag: str) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise PreprocessError(f"{path}: does not fit the chosen {what} architecture ({_one_line(err, 120)}); check "
                              f"{flag} and the model type") from None


# --------------------------------------------------------------------------------------------------------------
# SAM


def tiny_test_sam() -> nn.Module:
    """TEST-ONLY SAM: 256 px input, 2-block 64-wide image encoder, 32-d prompt space (random weights only).

    Same classes and data flow as SAM (segment_anything.modeling), ~100x cheaper than vit_b on a CPU.
    """
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    image_size, patch, dim = 256, 16, 32
    sam = Sam(
        image_encoder=ImageEncoderViT(
            img_size=image_size, patch_size=patch, embed_dim=64, depth=2, num_heads=2, mlp_ratio=2,
            out_chans=dim, qkv_bias=True, norm_layer=partial(nn.LayerNorm, eps=1e-6), use_rel_pos=True,
            window_size=4, global_attn_indexes=(1,),
        ),
        prompt_encoder=PromptEncoder(embed_dim=dim, image_embedding_size=(image_size // patch,) * 2,
                                     input_image_size=(image_size, image_size), mask_in_chans=4),
        mask_decoder=MaskDecoder(num_multimask_outputs=3, transformer_dim=dim,
                                 transformer=TwoWayTransformer(depth=2, embedding_dim=dim, mlp_dim=64, num_heads=2),
                                 iou_head_depth=2, iou_head_hidden_dim=32),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return sam.eval()


def sam_weights_name(model_type: str, checkpoint: Optional[str], random_weights: bool, seed: int) -> str:
    """Identity of the SAM weights for the masks stage's config hash."""
    if random_weights:
        return f"random(seed={seed})"
    return weights_name(checkpoint, SAM_CHECKPOINTS.get(model_type, ("?", None))[0])


def _sam_registry(model_type: str):
    if model_type == "mobile_sam":
        try:
            from mobile_sam import sam_model_registry  # type: ignore[import-not-found]
        except ImportError:
            raise PreprocessError("--sam-model-type mobile_sam needs the mobile_sam package (pip install "
                                  "git+https://github.com/ChaoningZhang/MobileSAM.git); it is not importable "
                                  "here") from None
        return sam_model_registry["vit_t"]
    from segment_anything import sam_model_registry

    if model_type not in ("vit_h", "vit_l", "vit_b"):
        raise PreprocessError(f"--sam-model-type {model_type!r}: use vit_h, vit_l, vit_b, mobile_sam or "
                              f"{TEST_MODEL} (tests only)")
    return sam_model_registry[model_type]


def resolve_sam_checkpoint(model_type: str, checkpoint: Optional[str], download: bool) -> Path:
    """Local SAM checkpoint for `model_type` (see resolve_weights_file)."""
    if model_type == TEST_MODEL:
        raise PreprocessError(f"--sam-model-type {TEST_MODEL} is a test-only architecture without weights; use it "
                              f"with --random-weights")
    _sam_registry(model_type)  # a clear error for unknown types / missing mobile_sam before any download
    name, url = SAM_CHECKPOINTS[model_type]
    return resolve_weights_file(f"SAM {model_type} checkpoint", "--sam-checkpoint", checkpoint, name, url, download)


def build_sam(
    model_type: str,
    checkpoint_path: Optional[Path],
    random_weights: bool,
    seed: int,
    device: torch.device,
) -> nn.Module:
    """A SAM model in eval mode on `device`: from `checkpoint_path`, or random weights seeded by `seed`."""
    torch.manual_seed(seed)
    if model_type == TEST_MODEL:
        if not random_weights:
            raise PreprocessError(f"--sam-model-type {TEST_MODEL} exists with --random-weights only (tests)")
        return tiny_test_sam().to(device)
    builder = _sam_registry(model_type)
    sam = builder(checkpoint=None)
    if not random_weights:
        assert checkpoint_path is not None
        state = _load_state_dict(checkpoint_path, f"SAM {model_type} checkpoint", "--sam-checkpoint")
        _load_into(sam, state, checkpoint_path, f"SAM {model_type}", "--sam-checkpoint")
    return sam.eval().to(device)


# --------------------------------------------------------------------------------------------------------------
# CLIP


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


def tiny_test_clip() -> nn.Module:
    """TEST-ONLY CLIP: 64 px input, 2-block 64-wide ViT/16 image tower, 1-block text tower, 64-d embeddings."""
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    return CLIP(embed_dim=TEST_CLIP_DIM, vision_cfg=CLIPVisionCfg(layers=2, width=64, head_width=32, patch_size=16,
                                                       image_size=64),
                text_cfg=CLIPTextCfg(width=32, heads=2, layers=1)).eval()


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

    if model == TEST_MODEL:
        raise PreprocessError(f"--clip-model {TEST_MODEL} is a test-only architecture without weights; use it with "
                              f"--random-weights")
    if model not in open_clip.list_models():
        raise PreprocessError(f"--clip-model {model!r} is not an open_clip model (e.g. ViT-B-16, ViT-L-14; see "
                              f"open_clip.list_models())")
    path = Path(pretrained).expanduser()
    if path.is_file():
        return path
    cfg = open_clip.get_pretrained_cfg(model, pretrained)
    if not cfg:
        if os.path.sep in pretrained or path.suffix:
            raise MissingWeightsError(f"open_clip checkpoint not found at {path}: pass an existing file or a tag to "
                                      f"--clip-pretrained")
        tags = ", ".join(open_clip.list_pretrained_tags_by_model(model)) or "none"
        raise PreprocessError(f"--clip-pretrained {pretrained!r} is neither a file nor a tag of {model} "
                              f"(tags: {tags})")
    hub = os.environ.get("HF_HOME", "~/.cache/huggingface")
    where = str(cache_dir) if cache_dir is not None else f"{hub}/hub"
    hint = (f"run once with network access (files cached under {where}; set --clip-cache-dir or HF_HOME), or "
            f"download the checkpoint and pass --clip-pretrained /path/to/open_clip_pytorch_model.bin")
    local = _cached_clip_file(cfg, cache_dir)
    if local is not None:
        return local
    if not download:
        raise MissingWeightsError(f"open_clip weights {model}/{pretrained} are not in the cache (--no-download): "
                                  f"{hint}")
    host = "huggingface.co" if cfg.get("hf_hub") else urllib.parse.urlparse(cfg.get("url", "")).hostname
    if host and not _reachable(host):
        # huggingface_hub would retry for ~50 s, logging every attempt, before giving up
        raise MissingWeightsError(f"open_clip weights {model}/{pretrained} are not in the cache and {host} cannot be "
                                  f"reached (offline?): {hint}")
    try:
        target = open_clip.pretrained.download_pretrained(cfg, cache_dir=str(cache_dir) if cache_dir else None)
    except Exception as err:
        raise MissingWeightsError(f"open_clip weights {model}/{pretrained} unavailable ({type(err).__name__}: "
                                  f"{_one_line(err, 100)}): {hint}") from None
    if not target or not Path(target).is_file():
        raise MissingWeightsError(f"open_clip weights {model}/{pretrained} unavailable: {hint}")
    return Path(target)


def _reachable(host: str, port: int = 443, timeout: float = 5.0) -> bool:
    """Whether a TCP connection to host:port opens (a cheap offline check before a download)."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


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
    if model == TEST_MODEL:
        return TEST_CLIP_DIM
    import open_clip

    cfg = open_clip.get_model_config(model)
    if not cfg:
        raise PreprocessError(f"--clip-model {model!r} is not an open_clip model (e.g. ViT-B-16; see "
                              f"open_clip.list_models())")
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
    import open_clip

    torch.manual_seed(seed)
    if model == TEST_MODEL:
        if not random_weights:
            raise PreprocessError(f"--clip-model {TEST_MODEL} exists with --random-weights only (tests)")
        clip = tiny_test_clip()
        embed_dim = TEST_CLIP_DIM
    else:
        embed_dim = clip_dim_of(model)  # also rejects a name that is no open_clip model
        tag_cfg = open_clip.get_pretrained_cfg(model, pretrained)
        try:
            # A file path hides the tag from open_clip, so pass on what the tag implies (OpenAI weights: QuickGELU).
            clip = open_clip.create_model(model, pretrained=None if random_weights else str(weights_path),
                                          force_quick_gelu=bool(tag_cfg.get("quick_gelu", False)))
        except Exception as err:
            raise PreprocessError(f"--clip-pretrained: cannot load {weights_path} into {model} "
                                  f"({type(err).__name__}: {_one_line(err, 120)})") from None
    cfg = {} if random_weights or model == TEST_MODEL else tag_cfg
    size = clip.visual.image_size
    size = int(size[0] if isinstance(size, (tuple, list)) else size)
    return ClipImageEncoder(
        model=clip.eval().to(device), image_size=size,
        mean=tuple(cfg.get("mean", OPENAI_CLIP_MEAN)), std=tuple(cfg.get("std", OPENAI_CLIP_STD)),
        embed_dim=embed_dim, device=device, half=half,
    )


# --------------------------------------------------------------------------------------------------------------
# DINOv2


@dataclass
class DinoFeatureExtractor:
    """A DINOv2-style ViT returning dense last-layer patch features."""

    model: nn.Module
    """timm VisionTransformer or the dinov2 hub model."""
    kind: str
    """"timm" or "hub"."""
    patch_size: int
    """Patch side in pixels."""
    feature_dim: int
    """C of the features."""
    device: torch.device
    """Where the model runs."""

    @torch.no_grad()
    def features(self, image: Tensor, grid: Tuple[int, int]) -> Tensor:
        """Normalised patch tokens [h, w, C] float32 (CPU) of image [3, H, W] RGB in [0, 1] on an h×w patch grid.

        The image is resized (bilinear, antialiased) to (h·patch, w·patch), so cell (i, j) covers the same
        normalised image area as cell (i, j) of the cache layout.
        """
        h, w = grid
        x = image.to(self.device, torch.float32)[None]
        x = F.interpolate(x, size=(h * self.patch_size, w * self.patch_size), mode="bilinear", align_corners=False,
                          antialias=True)
        mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        x = (x - mean) / std
        if self.kind == "hub":
            tokens = self.model.forward_features(x)["x_norm_patchtokens"]
        else:
            tokens = _timm_patch_tokens(self.model, x)
        return tokens.reshape(h, w, -1).float().cpu()


def _timm_patch_tokens(model: nn.Module, x: Tensor) -> Tensor:
    """Final-norm patch tokens [B, h·w, C] of a timm ViT at any input size (position embedding interpolated)."""
    tokens = model.patch_embed.proj(x)  # [B, C, h, w]; bypasses timm's fixed-input-size check
    batch, dim, h, w = tokens.shape
    tokens = tokens.flatten(2).transpose(1, 2)
    norm = getattr(model.patch_embed, "norm", None)
    if norm is not None:
        tokens = norm(tokens)
    pos = model.pos_embed
    cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
    side = int(round(math.sqrt(patch_pos.shape[1])))
    if (side, side) != (h, w):
        patch_pos = F.interpolate(patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2), size=(h, w),
                                  mode="bicubic", align_corners=False).permute(0, 2, 3, 1).reshape(1, h * w, dim)
    x = torch.cat([model.cls_token.expand(batch, -1, -1) + cls_pos, tokens + patch_pos], dim=1)
    x = model.norm(model.blocks(x))
    return x[:, 1:]


def tiny_test_dino() -> nn.Module:
    """TEST-ONLY DINO: 2-block 32-wide ViT/14 (timm), 56 px position grid, LayerScale like DINOv2."""
    from timm.models.vision_transformer import VisionTransformer

    return VisionTransformer(img_size=56, patch_size=DINO_PATCH_SIZE, embed_dim=32, depth=2, num_heads=2,
                             num_classes=0, init_values=1e-5).eval()


def dino_weights_name(model: str, weights: Optional[Path], random_weights: bool, seed: int) -> str:
    """Identity of the DINO weights for the dino stage config hash."""
    if random_weights:
        return f"random(seed={seed})"
    return weights_name(weights, f"{model}_pretrain.pth")


def resolve_dino_weights(model: str, weights: Optional[Path], download: bool) -> Path:
    """Local official DINOv2 checkpoint (`{model}_pretrain.pth`)."""
    if model == TEST_MODEL:
        raise PreprocessError(f"--dino-model {TEST_MODEL} is a test-only architecture without weights; use it with "
                              f"--random-weights")
    if model not in DINO_ARCHS:
        raise PreprocessError(f"--dino-model {model!r}: use one of {', '.join(DINO_ARCHS)}")
    return resolve_weights_file(f"DINOv2 {model} checkpoint", "--dino-weights", weights, f"{model}_pretrain.pth",
                                DINO_URL.format(name=model), download)


def build_dino(
    model: str,
    weights_path: Optional[Path],
    hub_dir: Optional[Path],
    random_weights: bool,
    seed: int,
    device: torch.device,
) -> DinoFeatureExtractor:
    """DINOv2 (or the test model) in eval mode: timm's ViT, or the torch.hub code of a local dinov2 clone."""
    torch.manual_seed(seed)
    if model == TEST_MODEL:
        if not random_weights:
            raise PreprocessError(f"--dino-model {TEST_MODEL} exists with --random-weights only (tests)")
        vit = tiny_test_dino()
        return DinoFeatureExtractor(vit.to(device), "timm", DINO_PATCH_SIZE, vit.embed_dim, device)
    if model not in DINO_ARCHS:
        raise PreprocessError(f"--dino-model {model!r}: use one of {', '.join(DINO_ARCHS)}")
    if hub_dir is not None:
        hub_dir = Path(hub_dir).expanduser()
        if not (hub_dir / "hubconf.py").is_file():
            raise PreprocessError(f"--dino-hub-dir {hub_dir}: no hubconf.py there; pass a clone of "
                                  f"https://github.com/facebookresearch/dinov2")
        try:
            vit = torch.hub.load(str(hub_dir), model, source="local", pretrained=False)
        except Exception as err:
            raise PreprocessError(f"--dino-hub-dir {hub_dir}: torch.hub could not build {model} "
                                  f"({type(err).__name__}: {_one_line(err, 120)})") from None
        kind = "hub"
    else:
        from timm.models.vision_transformer import VisionTransformer

        vit = VisionTransformer(img_size=518, patch_size=DINO_PATCH_SIZE, num_classes=0, init_values=1e-5,
                                **DINO_ARCHS[model])
        kind = "timm"
    if not random_weights:
        assert weights_path is not None
        state = _load_state_dict(weights_path, f"DINOv2 {model} checkpoint", "--dino-weights")
        state = {k: v for k, v in state.items() if k != "mask_token" or kind == "hub"}
        _load_into(vit, state, weights_path, f"DINOv2 {model}", "--dino-weights")
    return DinoFeatureExtractor(vit.eval().to(device), kind, DINO_PATCH_SIZE, DINO_ARCHS[model]["embed_dim"], device)
