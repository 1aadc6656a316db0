"""Write a semantic cache of realistic size with random content, for speed and memory measurements only.

Per view: a mask id map of `--masks` axis-aligned blocks (random sizes, painted large to small), unit random CLIP
embeddings per mask (D = the CLIP model's width, 512 for ViT-B-16), a pyramid of `--scales` tile scales on a 24 x 24
grid, and a DINO map at 1/8 of the image. Content is meaningless (labelled producer "random-benchmark", synthetic);
only the shapes are real.

    python benchmarks/random_cache.py --data ../shared/data/lego-400
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ilov3splat_ns.encoders.clip import clip_text_encoder_spec  # noqa: E402
from ilov3splat_ns.formats.cache_writer import CacheWriter  # noqa: E402


def image_paths(scene: Path) -> list:
    """Image files named by a blender (transforms_*.json) or nerfstudio (transforms.json) scene."""
    paths = []
    for transforms in sorted(scene.glob("transforms*.json")):
        for frame in json.loads(transforms.read_text())["frames"]:
            path = scene / frame["file_path"]
            paths.append(path if path.suffix else path.with_suffix(".png"))
    return sorted(set(paths))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="scene folder")
    parser.add_argument("--masks", type=int, default=40, help="masks per view")
    parser.add_argument("--scales", type=int, default=10, help="pyramid scales")
    parser.add_argument("--clip-model", default="ViT-B-16",
                        help="open_clip architecture recorded as the text encoder (random weights, seed 0): queries "
                        "of runs on this cache build it, so they run and can be timed")  # fmt: skip
    parser.add_argument("--dino-dim", type=int, default=16)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    scales = np.linspace(0.05, 0.5, args.scales).tolist()
    stages = {"masks": {"random": args.masks}, "clip": {}, "pyramid": {"scales": scales, "grid": [24, 24]},
              "dino": {"stride": 8}}  # fmt: skip
    # Random embeddings match no text encoder; a random-weights CLIP of a real architecture keeps the manifest
    # well-formed and lets queries build their text tower (a made-up name stopped ilov3splat-query).
    text_encoder = clip_text_encoder_spec(args.clip_model, "", random_weights=True, seed=0)
    writer = CacheWriter(args.data, "random-benchmark", stages, text_encoder, synthetic=True, dino_dim=args.dino_dim)
    paths = image_paths(args.data)
    for path in paths:
        width, height = Image.open(path).size
        ids = -np.ones((height, width), np.int32)
        sizes = np.sort(rng.uniform(0.05, 0.5, args.masks))[::-1]
        for k, size in enumerate(sizes):
            h, w = max(int(size * height), 1), max(int(size * width), 1)
            y, x = rng.integers(0, height - h + 1), rng.integers(0, width - w + 1)
            ids[y : y + h, x : x + w] = k
        present = np.unique(ids[ids >= 0])
        remap = -np.ones(args.masks, np.int32)
        remap[present] = np.arange(len(present))
        ids = np.where(ids >= 0, remap[np.maximum(ids, 0)], -1)

        def unit(*shape):
            v = rng.standard_normal(shape).astype(np.float32)
            return v / np.linalg.norm(v, axis=-1, keepdims=True)

        writer.write_view("masks", path.stem, ids)
        writer.write_view("clip", path.stem, unit(len(present), text_encoder.dim))
        writer.write_view("pyramid", path.stem, unit(args.scales, 24, 24, text_encoder.dim))
        writer.write_view("dino", path.stem, rng.standard_normal((height // 8, width // 8, args.dino_dim)))
    writer.finalize()
    print(f"wrote a random benchmark cache for {len(paths)} views to {writer.root}")


if __name__ == "__main__":
    main()
