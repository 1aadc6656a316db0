"""Test-only, few-layer SAM / CLIP / DINO architectures with random weights, registered under the name "tiny-test".

They have the same classes and data flow as the real models (segment_anything, open_clip, timm's DINOv2-style ViT)
at about 1/100 of the CPU cost, so preprocessing runs end to end in the tests. They live here, not in the package:
the user's CLI only knows real models. `register()` (called by conftest.py, and by benchmarks' --tiny mode) adds them
to the package's registries of random-weights-only architectures.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

from torch import nn

TINY = "tiny-test"
"""The name the tiny architectures are registered under (SAM model type, CLIP model, DINO model)."""
TINY_CLIP_DIM = 64
"""Embedding dimension of the tiny CLIP."""
TINY_DINO_DIM = 32
"""Feature dimension of the tiny DINO."""


def tiny_test_sam() -> nn.Module:
    """TEST-ONLY SAM: 256 px input, 2-block 64-wide image encoder, 32-d prompt space (random weights only).

    Same classes and data flow as SAM (segment_anything.modeling), ~100x cheaper than vit_b on a CPU.
    """
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    image_size, patch, dim = 256, 16, 32
    sam = Sam(
        image_encoder=ImageEncoderViT(
            img_size=image_size,
            patch_size=patch,
            embed_dim=64,
            depth=2,
            num_heads=2,
            mlp_ratio=2,
            out_chans=dim,
            qkv_bias=True,
            norm_layer=partial(nn.LayerNorm, eps=1e-6),
            use_rel_pos=True,
            window_size=4,
            global_attn_indexes=(1,),
        ),
        prompt_encoder=PromptEncoder(
            embed_dim=dim,
            image_embedding_size=(image_size // patch,) * 2,
            input_image_size=(image_size, image_size),
            mask_in_chans=4,
        ),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer_dim=dim,
            transformer=TwoWayTransformer(depth=2, embedding_dim=dim, mlp_dim=64, num_heads=2),
            iou_head_depth=2,
            iou_head_hidden_dim=32,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return sam.eval()


def tiny_test_clip() -> nn.Module:
    """TEST-ONLY CLIP: 64 px input, 2-block 64-wide ViT/16 image tower, 1-block text tower, 64-d embeddings."""
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    return CLIP(
        embed_dim=TINY_CLIP_DIM,
        vision_cfg=CLIPVisionCfg(layers=2, width=64, head_width=32, patch_size=16, image_size=64),
        text_cfg=CLIPTextCfg(width=32, heads=2, layers=1),
    ).eval()


def tiny_test_dino() -> nn.Module:
    """TEST-ONLY DINO: 2-block 32-wide ViT/14 (timm), 56 px position grid, LayerScale like DINOv2."""
    from timm.models.vision_transformer import VisionTransformer

    return VisionTransformer(
        img_size=56, patch_size=14, embed_dim=32, depth=2, num_heads=2, num_classes=0, init_values=1e-5
    ).eval()


def tiny_config(scene: Path, **overrides):
    """ilov3splat-preprocess's PreprocessConfig for `scene` with the tiny random models; SAM filters off so random
    weights still give masks."""
    from ilov3splat_ns.preprocess.cli import PreprocessConfig

    settings = dict(
        data=scene,
        device="cpu",
        random_weights=True,
        progress=False,
        sam_model_type="tiny-test",
        clip_model="tiny-test",
        dino_model="tiny-test",
        sam_points_per_side=6,
        sam_pred_iou_thresh=0.0,
        sam_stability_score_thresh=0.0,
        sam_box_nms_thresh=1.0,
        sam_crop_n_layers=0,
        sam_min_mask_region_area=0,
        mask_nms_iou_thresh=1.0,
        mask_nms_inner_thresh=1.0,
        mask_nms_score_thresh=-1.0,
        mask_min_visible_pixels=4,
        pyramid_num_scales=3,
        pyramid_grid_long_side=8,
        dino_short_side=56,
        dino_pca_views=4,
    )
    settings.update(overrides)
    return PreprocessConfig(**settings)


def register() -> None:
    """Add the tiny architectures to the package's random-weights-only registries (idempotent)."""
    from ilov3splat_ns.encoders.clip import EXTRA_ARCHITECTURES
    from ilov3splat_ns.preprocess.models import EXTRA_DINO_ARCHITECTURES, EXTRA_SAM_ARCHITECTURES

    EXTRA_SAM_ARCHITECTURES[TINY] = tiny_test_sam
    EXTRA_ARCHITECTURES[TINY] = (tiny_test_clip, TINY_CLIP_DIM)
    EXTRA_DINO_ARCHITECTURES[TINY] = (tiny_test_dino, TINY_DINO_DIM)
