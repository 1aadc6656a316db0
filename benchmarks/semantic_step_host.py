"""Host cost of the semantic part of a joint training step: target sampling + semantic losses + backward.

One view of the size `benchmarks/random_cache.py` writes for lego-400 (400x400 masks with 40 masks, 512-d CLIP, a
10-scale 24x24 pyramid, DINO at 1/8), 4096 pixels per step, a random rendered feature map [H, W, 32]. Compares the
per-step host reads of the memory-mapped cache (`targets_on_device` off) with the device path (the view read once
into host memory, uploaded per step, sampled there), and the device path through torch.compile (the model's
`semantic_compile`: sampling, decoders and losses as one compiled graph; modes "default" and "reduce-overhead"
on CUDA). On CUDA also counts the host-GPU syncs of one step (torch.cuda.set_sync_debug_mode) and reports host
time (until the step is queued), wall time (synchronised) and the first step's time (compiling).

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
from ilov3splat_ns.data.view_tensors import ViewTensorCache
from ilov3splat_ns.fields.language_field import LanguageFieldConfig
from ilov3splat_ns.fields.semantic_heads import SemanticHeads, SemanticLossWeights
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.formats.npy import atomic_save_npy, memmap_npy
from ilov3splat_ns.ilov3splat_model import _sampled_semantic_terms, _semantic_terms, semantic_losses_at_pixels
from ilov3splat_ns.kernels.compiled import CompiledFunction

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
    parser.add_argument("--compile", nargs="*", default=None,
                        help="torch.compile modes to add (default on CUDA: default reduce-overhead)")  # fmt: skip
    args = parser.parse_args()
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    if cuda and device.index is None:  # ViewSemantics compares devices: "cuda" is not "cuda:0"
        device = torch.device("cuda", torch.cuda.current_device())
    heads = SemanticHeads(LanguageFieldConfig(), args.clip_dim, 8, 8, 16, 256, 3).to(device)
    modes = args.compile if args.compile is not None else (["default", "reduce-overhead"] if cuda else [])
    with tempfile.TemporaryDirectory() as tmp:
        view = write_view(Path(tmp), args.size, args.masks, args.scales, args.clip_dim)
        feature_map = torch.randn(args.size, args.size, heads.feature_dim, device=device, requires_grad=True)
        cache = ViewTensorCache(1 << 30, pin_memory=cuda)
        print(f"torch {torch.__version__}, device {torch.cuda.get_device_name(device) if cuda else 'cpu'}, threads "
              f"{torch.get_num_threads()}, view {args.size}x{args.size}, {args.pixels} pixels")  # fmt: skip
        variants = [("memory-mapped reads per step", None, None), ("device sampling", cache, None)]
        variants += [(f"device sampling, compiled {mode}", cache, mode) for mode in modes]
        for name, tensor_cache, mode in variants:
            functions = (CompiledFunction(_semantic_terms, mode), CompiledFunction(_sampled_semantic_terms, mode))

            def step():
                semantics = ViewSemantics(view, args.size, args.size, device, 0.5, tensor_cache)
                H = W = args.size
                pixels = torch.randint(H * W, (args.pixels,), device=device)
                rows, cols = pixels // W, pixels % W
                scale = 0.05 + 0.45 * torch.rand(args.pixels, device=device)
                losses = semantic_losses_at_pixels(heads, WEIGHTS, functions, feature_map[rows, cols], rows, cols, H, W,
                                                   scale, semantics, 1.0)  # fmt: skip
                sum(losses.values()).backward()

            try:
                t0 = time.perf_counter()
                step()
                if cuda:
                    torch.cuda.synchronize()
                first = time.perf_counter() - t0
                for _ in range(2):
                    step()
            except Exception as error:  # noqa: BLE001 - report and go on with the other variants
                print(f"{name:>36}: failed ({type(error).__name__}: {str(error)[:200]})", flush=True)
                continue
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
            fallback = " (fell back to eager)" if mode is not None and not functions[1].compiled else ""
            print(f"{name:>36}: host {host / args.steps * 1e3:7.2f} ms/step, wall {wall:7.2f} ms/step, "
                  f"syncs per step {syncs}, first step {first:.1f} s{fallback}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
