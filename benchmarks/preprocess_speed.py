"""Seconds per image of each preprocessing stage (docs/method.md §1) at 1000×750, with RANDOM weights.

Random weights have the real architectures' cost but not their outputs, so:

- masks: SAM's filters are off (pred-IoU / stability thresholds 0, no small-region cleanup), so every prompt's mask
  goes through SAM's post-processing, box NMS, our mask NMS and painting: an upper bound for those steps (real
  weights drop many masks early). The SAM image encoder runs once per crop (1 + 4 with --crop-n-layers 1).
- clip: a fixed id map of --num-masks rectangles (random SAM masks are not a realistic set), crops embedded in
  batches of --clip-batch-size;
- pyramid: --num-scales scales on a --grid-long-side grid (10 × 24×32 = 7680 tiles at the defaults);
- dino: DINOv2 ViT-S/14 at short side 518 (37×49 patches) plus the PCA projection (the scene fit costs one more
  DINO pass over at most 32 views).

    python benchmarks/preprocess_speed.py --device cuda                # ViT-H and ViT-B SAM, ViT-B-16 CLIP
    python benchmarks/preprocess_speed.py --device cpu --tiny          # check the script (test-only tiny models)

Each stage runs once untimed (warm-up), then --repeats times; the median is printed as a markdown table, with
peak CUDA memory per stage. --json PATH also writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import torch

from ilov3splat_ns.encoders.clip import build_clip
from ilov3splat_ns.formats.cache_layout import grid_shape
from ilov3splat_ns.preprocess.clip_embeddings import embed_masks, embed_pyramid, pyramid_scales
from ilov3splat_ns.preprocess.dino_features import CovarianceAccumulator, dino_grid
from ilov3splat_ns.preprocess.models import DINO_PATCH_SIZE, build_dino, build_sam
from ilov3splat_ns.preprocess.sam_masks import MaskGeneratorSettings, generate_id_map, make_mask_generator
from ilov3splat_ns.utils.io import atomic_write_text


def synthetic_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """[H, W, 3] uint8: smooth random colour field (upsampled noise) with a few flat rectangles."""
    rng = np.random.default_rng(seed)
    coarse = torch.from_numpy(rng.random((1, 3, max(2, height // 50), max(2, width // 50)))).float()
    image = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bicubic", align_corners=False)[0]
    image = image.clamp(0, 1).permute(1, 2, 0).numpy()
    for _ in range(8):
        y, x = rng.integers(0, height - 10), rng.integers(0, width - 10)
        image[y : y + rng.integers(10, height // 3), x : x + rng.integers(10, width // 3)] = rng.random(3)
    return (image * 255).astype(np.uint8)


def rectangle_id_map(height: int, width: int, num_masks: int, seed: int = 1) -> np.ndarray:
    """[H, W] int32 id map of `num_masks` random rectangles painted larger first (all visible, ids 0..K-1)."""
    rng = np.random.default_rng(seed)
    id_map = np.full((height, width), -1, dtype=np.int32)
    sides = sorted(
        (
            (int(rng.integers(height // 20, height // 2)), int(rng.integers(width // 20, width // 2)))
            for _ in range(num_masks)
        ),
        key=lambda s: -s[0] * s[1],
    )
    for k, (h, w) in enumerate(sides):
        y, x = rng.integers(0, height - h), rng.integers(0, width - w)
        id_map[y : y + h, x : x + w] = k
    present = np.unique(id_map[id_map >= 0])  # renumber in case a rectangle got fully covered
    lookup = np.full(num_masks + 1, -1, dtype=np.int32)
    lookup[present + 1] = np.arange(present.size)
    return lookup[id_map + 1]


def timed(fn: Callable[[], object], device: torch.device, repeats: int) -> Dict[str, float]:
    """Median seconds over `repeats` runs after one warm-up, and the peak CUDA memory (GiB) of those runs."""
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times: List[float] = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None
    return {"seconds": statistics.median(times), "peak_gib": peak}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", choices=["cpu", "cuda"])
    parser.add_argument("--tiny", action="store_true", help="test-only tiny models on a 128x96 image (CPU check)")
    parser.add_argument("--sam-models", nargs="+", default=["vit_h", "vit_b"])
    parser.add_argument("--clip-model", default="ViT-B-16")
    parser.add_argument("--dino-model", default="dinov2_vits14")
    parser.add_argument("--width", type=int, default=1000)
    parser.add_argument("--height", type=int, default=750)
    parser.add_argument("--points-per-side", type=int, default=32)
    parser.add_argument("--points-per-batch", type=int, default=64)
    parser.add_argument("--crop-n-layers", type=int, default=1)
    parser.add_argument("--num-masks", type=int, default=50, help="K of the fixed id map of the clip stage")
    parser.add_argument("--num-scales", type=int, default=10)
    parser.add_argument("--grid-long-side", type=int, default=32)
    parser.add_argument("--clip-batch-size", type=int, default=128)
    parser.add_argument("--dino-short-side", type=int, default=518)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.tiny:
        # the tests' few-layer models (tests/tiny_models.py), registered under "tiny-test"
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from tiny_models import TINY, register

        register()
        args.sam_models, args.clip_model, args.dino_model = [TINY], TINY, TINY
        args.width, args.height, args.points_per_side, args.crop_n_layers = 128, 96, 8, 0
        args.num_masks, args.num_scales, args.grid_long_side, args.dino_short_side = 10, 3, 8, 112
        args.repeats = min(args.repeats, 2)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("benchmarks/preprocess_speed.py: --device cuda but no CUDA device; use --device cpu", file=sys.stderr)
        return 1
    device = torch.device(args.device)
    image = synthetic_image(args.height, args.width)
    image_t = torch.from_numpy(image).to(device).permute(2, 0, 1).float() / 255
    rows: List[Dict[str, object]] = []

    settings = MaskGeneratorSettings(
        points_per_side=args.points_per_side,
        points_per_batch=args.points_per_batch,
        pred_iou_thresh=0.0,
        stability_score_thresh=0.0,
        crop_n_layers=args.crop_n_layers,
        min_mask_region_area=0,
        nms_score_thresh=-1.0,
    )
    for sam_type in args.sam_models:
        generator = make_mask_generator(build_sam(sam_type, None, True, 0, device), settings)
        counts = {}

        def run_sam():
            counts.update(generate_id_map(generator, image, settings)[1])

        result = timed(run_sam, device, args.repeats)
        prompts = args.points_per_side**2 * (1 + sum(4 ** (i + 1) for i in range(args.crop_n_layers)))
        rows.append(
            {
                "stage": "masks",
                "model": f"SAM {sam_type}",
                **result,
                "notes": f"{prompts} prompts, {counts.get('proposals')} proposals -> {counts.get('painted')} "
                f"masks; filters off (upper bound)",
            }
        )
        generator = None  # free the SAM before the next one is built
        if device.type == "cuda":
            torch.cuda.empty_cache()

    clip = build_clip(args.clip_model, "", None, True, 0, device, half=True)
    id_map = torch.from_numpy(rectangle_id_map(args.height, args.width, args.num_masks).astype(np.int64))
    num_masks = int(id_map.max()) + 1
    result = timed(
        lambda: embed_masks(clip, image_t, id_map, num_masks, args.clip_batch_size, 0.0), device, args.repeats
    )
    half = " fp16" if device.type == "cuda" else ""
    rows.append(
        {
            "stage": "clip",
            "model": f"CLIP {args.clip_model}{half}",
            **result,
            "notes": f"{num_masks} mask crops at {clip.image_size} px",
        }
    )
    scales = pyramid_scales(args.num_scales, 0.05, 0.5) if args.num_scales > 1 else (0.05,)
    grid = grid_shape(args.height, args.width, args.grid_long_side)
    result = timed(lambda: embed_pyramid(clip, image_t, scales, grid, args.clip_batch_size, 0.0), device, args.repeats)
    rows.append(
        {
            "stage": "pyramid",
            "model": f"CLIP {args.clip_model}{half}",
            **result,
            "notes": f"{len(scales)} scales x {grid[0]}x{grid[1]} = {len(scales) * grid[0] * grid[1]} tiles",
        }
    )
    clip = None

    dino = build_dino(args.dino_model, None, None, True, 0, device)
    dgrid = dino_grid(args.height, args.width, args.dino_short_side, DINO_PATCH_SIZE)
    accumulator = CovarianceAccumulator(dino.feature_dim)
    accumulator.add(dino.features(image_t, dgrid))
    pca = accumulator.fit(16)
    result = timed(lambda: pca.project(dino.features(image_t, dgrid)), device, args.repeats)
    rows.append(
        {
            "stage": "dino",
            "model": f"DINOv2 {args.dino_model}",
            **result,
            "notes": f"{dgrid[0]}x{dgrid[1]} patches, PCA to 16",
        }
    )

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    print(f"\nRANDOM weights, {args.width}x{args.height} image, {name}, median of {args.repeats} after a warm-up\n")
    print("| stage | model | s / image | peak GiB | notes |")
    print("| --- | --- | ---: | ---: | --- |")
    for row in rows:
        peak = "" if row["peak_gib"] is None else f"{row['peak_gib']:.2f}"
        print(f"| {row['stage']} | {row['model']} | {row['seconds']:.3f} | {peak} | {row['notes']} |")
    if args.json is not None:
        atomic_write_text(
            args.json,
            json.dumps(
                {"device": name, "width": args.width, "height": args.height, "random_weights": True, "rows": rows},
                indent=1,
            ),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
