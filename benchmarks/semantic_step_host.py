"""Host cost of the semantic part of a joint training step: target sampling + semantic losses + backward.

One view of the size `benchmarks/random_cache.py` writes for lego-400 (400x400 masks with 40 masks, 512-d CLIP, a
10-scale 24x24 pyramid, DINO at 1/8), 4096 pixels per step, a random rendered feature map [H, W, 32]. Compares the
per-step numpy reads of the memory-mapped cache (`targets_on_device` off) with the device path (the view read once
into host memory, uploaded per step, sampled there). On CUDA also counts the host-GPU syncs of one step
(torch.cuda.set_sync_debug_mode) and reports host time (until the step is queued) and wall time (synchronised).

    python benchmarks/semantic_step_host.py --device cuda
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ilov3splat_ns.data.datamanager import ViewSemantics
from ilov3splat_ns.data.targets import pixel_centers_uv
from ilov3splat_ns.data.view_tensors import ViewTensorCache
from ilov3splat_ns.fields.language_field import LanguageFieldConfig
from ilov3splat_ns.fields.semantic_heads import SemanticHeads, SemanticLossWeights
from ilov3splat_ns.formats.cache import ViewCache, atomic_save_npy, memmap_npy

WEIGHTS = SemanticLossWeights(language=0.1, instance=1.0, dino=0.1, huber_delta=1.25, margin=1.0, neg_weight=1.0,
                              reduction="mean")  # fmt: skip


def write_view(folder: Path, size: int, masks: int, scales: int, clip_dim: int) -> ViewCache:
    """A random view on disk, memory-mapped back as the data manager reads it."""
    rng = np.random.default_rng(0)
    ids = -np.ones((size, size), np.int16)
    for k, side in enumerate(np.sort(rng.uniform(0.05, 0.5, masks))[::-1]):
        h = max(int(side * size), 1)
        y, x = rng.integers(0, size - h + 1, 2)
        ids[y : y + h, x : x + h] = k

    def unit(*shape):
        v = rng.standard_normal(shape).astype(np.float32)
        return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float16)

    arrays = {"masks": ids, "clip": unit(masks, clip_dim), "pyramid": unit(scales, 24, 24, clip_dim),
              "dino": rng.standard_normal((size // 8, size // 8, 16)).astype(np.float16)}  # fmt: skip
    for name, array in arrays.items():
        atomic_save_npy(folder / f"{name}.npy", array)
    mm = {name: memmap_npy(folder / f"{name}.npy") for name in arrays}
    return ViewCache(stem="view", height=size, width=size, masks=mm["masks"], clip=mm["clip"], pyramid=mm["pyramid"],
                     pyramid_scales=tuple(np.linspace(0.05, 0.5, scales).tolist()), dino=mm["dino"])  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--size", type=int, default=400)
    parser.add_argument("--masks", type=int, default=40)
    parser.add_argument("--scales", type=int, default=10)
    parser.add_argument("--clip-dim", type=int, default=512)
    parser.add_argument("--pixels", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    heads = SemanticHeads(LanguageFieldConfig(), args.clip_dim, 8, 8, 16, 256, 3).to(device)
    with tempfile.TemporaryDirectory() as tmp:
        view = write_view(Path(tmp), args.size, args.masks, args.scales, args.clip_dim)
        feature_map = torch.randn(args.size, args.size, heads.feature_dim, device=device, requires_grad=True)
        cache = ViewTensorCache(1 << 30, pin_memory=cuda)
        print(f"torch {torch.__version__}, device {torch.cuda.get_device_name(device) if cuda else 'cpu'}, threads "
              f"{torch.get_num_threads()}, view {args.size}x{args.size}, {args.pixels} pixels")  # fmt: skip
        for name, tensor_cache in (("numpy reads per step", None), ("device sampling", cache)):

            def step():
                semantics = ViewSemantics(view, args.size, args.size, device, 0.5, tensor_cache)
                H = W = args.size
                pixels = torch.randint(H * W, (args.pixels,), device=device)
                rows, cols = pixels // W, pixels % W
                scale = 0.05 + 0.45 * torch.rand(args.pixels, device=device)
                t = semantics.sample(pixel_centers_uv(rows, cols, H, W), scale)
                losses = heads.losses(feature_map[rows, cols], t.clip_target, t.clip_valid, t.mask_ids, t.dino_target,
                                      scale, WEIGHTS, 1.0, num_masks=semantics.num_masks)  # fmt: skip
                sum(losses.values()).backward()

            for _ in range(3):
                step()
            syncs = "n/a"
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.set_sync_debug_mode("warn")
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    step()
                torch.cuda.set_sync_debug_mode(0)
                syncs = str(sum("synchroniz" in str(w.message) for w in caught))
                torch.cuda.synchronize()
            host = 0.0
            start = time.perf_counter()
            for _ in range(args.steps):
                t0 = time.perf_counter()
                step()
                host += time.perf_counter() - t0
            if cuda:
                torch.cuda.synchronize()
            wall = (time.perf_counter() - start) / args.steps * 1e3
            print(f"{name:>22}: host {host / args.steps * 1e3:7.2f} ms/step, wall {wall:7.2f} ms/step, "
                  f"syncs per step {syncs}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
