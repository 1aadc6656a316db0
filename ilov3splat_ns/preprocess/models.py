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
network: FOR TESTS AND TIMING ONLY (the outputs mean nothing). `EXTRA_SAM_ARCHITECTURES` / `EXTRA_DINO_ARCHITECTURES`
(and `ilov3splat_ns.encoders.clip.EXTRA_ARCHITECTURES`) hold architectures registered by code that exist with random
weights only; the tests register few-layer models there. The weights resolver is `ilov3splat_ns.encoders.weights`,
CLIP lives in `ilov3splat_ns.encoders.clip`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ilov3splat_ns.encoders.weights import load_into, load_state_dict_file, one_line, resolve_weights_file, weights_name
from ilov3splat_ns.errors import Ilov3SplatError

EXTRA_SAM_ARCHITECTURES: Dict[str, Callable[[], nn.Module]] = {}
"""SAM model type -> builder of a randomly initialised segment_anything `Sam`; random weights only."""
EXTRA_DINO_ARCHITECTURES: Dict[str, Tuple[Callable[[], nn.Module], int]] = {}
"""DINO model name -> (builder of a randomly initialised ViT with DINOv2's token layout, feature dim)."""

SAM_CHECKPOINTS = {
    "vit_h": ("sam_vit_h_4b8939.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth"),
    "vit_l": ("sam_vit_l_0b3195.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth"),
    "vit_b": ("sam_vit_b_01ec64.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth"),
    "mobile_sam": ("mobile_sam.pt", "https://github.com/ChaoningZhang/MobileSAM/raw/master/weights/mobile_sam.pt"),
}
"""SAM model type -> (official checkpoint file name, download URL)."""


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


class PreprocessError(Ilov3SplatError):
    """Bad preprocessing input or setting; the message is one line naming the file/flag and the fix."""


def resolve_device(device: str) -> torch.device:
    """ "auto" -> cuda when available, else cpu; "cuda" without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise PreprocessError("--device cuda: no CUDA device is available; use --device cpu (slow) or auto")
    if device not in ("cpu", "cuda"):
        raise PreprocessError(f"--device {device!r}: use auto, cuda or cpu")
    return torch.device(device)


# --------------------------------------------------------------------------------------------------------------
# SAM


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
            raise PreprocessError(
                "--sam-model-type mobile_sam needs the mobile_sam package (pip install "
                "git+https://github.com/ChaoningZhang/MobileSAM.git); it is not importable "
                "here"
            ) from None
        return sam_model_registry["vit_t"]
    from segment_anything import sam_model_registry

    if model_type not in ("vit_h", "vit_l", "vit_b"):
        raise PreprocessError(f"--sam-model-type {model_type!r}: use vit_h, vit_l, vit_b or mobile_sam")
    return sam_model_registry[model_type]


def resolve_sam_checkpoint(model_type: str, checkpoint: Optional[str], download: bool) -> Path:
    """Local SAM checkpoint for `model_type` (see resolve_weights_file)."""
    if model_type in EXTRA_SAM_ARCHITECTURES:
        raise PreprocessError(
            f"--sam-model-type {model_type} is an architecture registered without weights; use it with --random-weights"
        )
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
    if model_type in EXTRA_SAM_ARCHITECTURES:
        if not random_weights:
            raise PreprocessError(f"--sam-model-type {model_type} exists with --random-weights only")
        return EXTRA_SAM_ARCHITECTURES[model_type]().eval().to(device)
    builder = _sam_registry(model_type)
    sam = builder(checkpoint=None)
    if not random_weights:
        assert checkpoint_path is not None
        state = load_state_dict_file(checkpoint_path, f"SAM {model_type} checkpoint", "--sam-checkpoint")
        load_into(sam, state, checkpoint_path, f"SAM {model_type}", "--sam-checkpoint")
    return sam.eval().to(device)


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
        x = F.interpolate(
            x, size=(h * self.patch_size, w * self.patch_size), mode="bilinear", align_corners=False, antialias=True
        )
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
        patch_pos = (
            F.interpolate(
                patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2),
                size=(h, w),
                mode="bicubic",
                align_corners=False,
            )
            .permute(0, 2, 3, 1)
            .reshape(1, h * w, dim)
        )
    x = torch.cat([model.cls_token.expand(batch, -1, -1) + cls_pos, tokens + patch_pos], dim=1)
    x = model.norm(model.blocks(x))
    return x[:, 1:]


def dino_weights_name(model: str, weights: Optional[Path], random_weights: bool, seed: int) -> str:
    """Identity of the DINO weights for the dino stage config hash."""
    if random_weights:
        return f"random(seed={seed})"
    return weights_name(weights, f"{model}_pretrain.pth")


def resolve_dino_weights(model: str, weights: Optional[Path], download: bool) -> Path:
    """Local official DINOv2 checkpoint (`{model}_pretrain.pth`)."""
    if model in EXTRA_DINO_ARCHITECTURES:
        raise PreprocessError(
            f"--dino-model {model} is an architecture registered without weights; use it with --random-weights"
        )
    if model not in DINO_ARCHS:
        raise PreprocessError(f"--dino-model {model!r}: use one of {', '.join(DINO_ARCHS)}")
    return resolve_weights_file(
        f"DINOv2 {model} checkpoint",
        "--dino-weights",
        weights,
        f"{model}_pretrain.pth",
        DINO_URL.format(name=model),
        download,
    )


def build_dino(
    model: str,
    weights_path: Optional[Path],
    hub_dir: Optional[Path],
    random_weights: bool,
    seed: int,
    device: torch.device,
) -> DinoFeatureExtractor:
    """DINOv2 (or a registered random-only architecture) in eval mode: timm's ViT, or the torch.hub code of a local dinov2 clone."""
    torch.manual_seed(seed)
    if model in EXTRA_DINO_ARCHITECTURES:
        if not random_weights:
            raise PreprocessError(f"--dino-model {model} exists with --random-weights only")
        build, feature_dim = EXTRA_DINO_ARCHITECTURES[model]
        return DinoFeatureExtractor(build().eval().to(device), "timm", DINO_PATCH_SIZE, feature_dim, device)
    if model not in DINO_ARCHS:
        raise PreprocessError(f"--dino-model {model!r}: use one of {', '.join(DINO_ARCHS)}")
    if hub_dir is not None:
        hub_dir = Path(hub_dir).expanduser()
        if not (hub_dir / "hubconf.py").is_file():
            raise PreprocessError(
                f"--dino-hub-dir {hub_dir}: no hubconf.py there; pass a clone of "
                f"https://github.com/facebookresearch/dinov2"
            )
        try:
            vit = torch.hub.load(str(hub_dir), model, source="local", pretrained=False)
        except Exception as err:
            raise PreprocessError(
                f"--dino-hub-dir {hub_dir}: torch.hub could not build {model} "
                f"({type(err).__name__}: {one_line(err, 120)})"
            ) from None
        kind = "hub"
    else:
        from timm.models.vision_transformer import VisionTransformer

        vit = VisionTransformer(
            img_size=518, patch_size=DINO_PATCH_SIZE, num_classes=0, init_values=1e-5, **DINO_ARCHS[model]
        )
        kind = "timm"
    if not random_weights:
        assert weights_path is not None
        state = load_state_dict_file(weights_path, f"DINOv2 {model} checkpoint", "--dino-weights")
        state = {k: v for k, v in state.items() if k != "mask_token" or kind == "hub"}
        load_into(vit, state, weights_path, f"DINOv2 {model}", "--dino-weights")
    return DinoFeatureExtractor(vit.eval().to(device), kind, DINO_PATCH_SIZE, DINO_ARCHS[model]["embed_dim"], device)
