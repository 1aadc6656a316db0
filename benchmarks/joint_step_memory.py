"""Time and peak GPU memory of one joint training step at the authors' capacity, by language-field variant.

One step = per-Gaussian features (language code from the authors' two 12-level 2^19 grids, 8-d instance, 8-d
DINO), one fused rasterisation with RGB (gsplat), the semantic losses at 4096 pixels against random targets, and
the backward through everything. The RGB-only step (what splatfacto rasterises) is the baseline. Gaussians are
random, some outside the view (the visible fraction is printed), 1000x750 pixels.

    python benchmarks/joint_step_memory.py --gaussians 300000

Variants: the fused full-resolution render of RGB and features (before), the semantic channels on a pixel lattice
(`kernels/lattice.py`), with the losses compiled (`kernels/compiled.py`), and with the language field at every
Gaussian (no visible-set sync). Prints a table (ms per step, host ms until the step is queued, peak MB of the whole
step including tables, gradients and Gaussians).
"""

import argparse
import math
import time

import torch

from ilov3splat_ns.data.targets import SampledTargets
from ilov3splat_ns.fields.language_field import LanguageFieldConfig
from ilov3splat_ns.fields.semantic_heads import SemanticHeads, SemanticLossWeights
from ilov3splat_ns.ilov3splat_model import _sampled_semantic_terms, _semantic_terms, semantic_losses_at_pixels
from ilov3splat_ns.kernels.backend import rasterize, visible_gaussians
from ilov3splat_ns.kernels.compiled import CompiledFunction
from ilov3splat_ns.kernels.lattice import LATTICE_TILE_SIZE, auto_stride, random_lattice

WIDTH, HEIGHT, PIXELS = 1000, 750, 4096
WEIGHTS = SemanticLossWeights(language=0.1, instance=1.0, dino=0.1, huber_delta=1.25, margin=1.0, neg_weight=1.0,
                              reduction="mean")  # fmt: skip


def scene(n: int, device: torch.device) -> dict:
    """Random Gaussians in [-1.5, 1.5]^3 seen from z = 2.5 (the box's near corners lie outside the view)."""
    g = torch.Generator(device="cpu").manual_seed(0)
    params = {
        "means": (torch.rand(n, 3, generator=g) * 3 - 1.5),
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        "log_scales": torch.full((n, 3), math.log(0.01)) + 0.3 * torch.randn(n, 3, generator=g),
        "opacity_logits": torch.randn(n, generator=g),
        "rgb": torch.rand(n, 3, generator=g),
        "instance": 0.01 * torch.randn(n, 8, generator=g),
        "dino": torch.zeros(n, 8),
    }
    return {k: v.to(device).requires_grad_(True) for k, v in params.items()}


def camera(device: torch.device):
    viewmat = torch.eye(4, device=device)
    viewmat[2, 3] = 2.5  # world origin 2.5 in front of the camera (OpenCV convention: +z forward)
    f = 0.8 * WIDTH  # 64° horizontal field of view
    K = torch.tensor([[f, 0, WIDTH / 2], [0, f, HEIGHT / 2], [0, 0, 1]], device=device)
    return viewmat[None], K[None]


_TARGETS: dict = {}


def targets(device: torch.device) -> tuple:
    """Random pixels and targets, made once on the device (the trainer's cache sampling is not measured here)."""
    if device not in _TARGETS:
        g = torch.Generator(device="cpu").manual_seed(1)
        _TARGETS[device] = tuple(t.to(device) for t in (
            torch.randperm(WIDTH * HEIGHT, generator=g)[:PIXELS],
            torch.nn.functional.normalize(torch.randn(PIXELS, 512, generator=g), dim=-1),
            torch.ones(PIXELS, dtype=torch.bool),
            torch.randint(-1, 30, (PIXELS,), generator=g),
            torch.randn(PIXELS, 16, generator=g),
            0.05 + 0.45 * torch.rand(PIXELS, generator=g),
        ))  # fmt: skip
    return _TARGETS[device]


class FixedTargets:
    """The benchmark's targets in the data manager's shape: `sample` returns them whatever the pixels."""

    num_masks = 30

    def __init__(self, device: torch.device):
        _, clip, valid, masks, dino_target, _ = targets(device)
        self.targets = SampledTargets(clip, valid, masks, dino_target)

    def sample(self, pixel_uv, scale=None):
        return self.targets


def step(p: dict, heads, aabb, variant: str, viewmat, K, functions=None) -> None:
    scales, opacities = torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"])
    colors = p["rgb"]
    visible_only = "all" not in variant
    lattice = None
    if heads is not None and "lattice" in variant:
        min_pixels = 0 if "tile16" in variant else None  # the stride of the first measurement, 16x16 tiles
        stride = auto_stride(HEIGHT, WIDTH, PIXELS) if min_pixels is None else auto_stride(HEIGHT, WIDTH, PIXELS, 0)
        lattice = random_lattice(HEIGHT, WIDTH, stride)
    if heads is not None and lattice is None:
        visible = None
        if visible_only:
            visible = visible_gaussians(p["means"], p["quats"], scales, viewmat, K, WIDTH, HEIGHT)
        colors = torch.cat([colors, heads.gaussian_features(p["means"], p["instance"], p["dino"], aabb, visible)], -1)
    render, _, _ = rasterize(p["means"], p["quats"], scales, opacities, colors, viewmat, K, WIDTH, HEIGHT,
                             packed=False, backend="auto")  # fmt: skip
    loss = render[..., :3].square().mean()
    if heads is not None:
        if lattice is None:
            feature_map, h, w = render[0, ..., 3:], HEIGHT, WIDTH
        else:
            K_l, eps2d, h, w = lattice.intrinsics(K), lattice.eps2d(), lattice.lattice_height, lattice.lattice_width
            visible = visible_gaussians(p["means"], p["quats"], scales, viewmat, K_l, w, h, eps2d=eps2d)
            features = heads.gaussian_features(p["means"], p["instance"], p["dino"], aabb,
                                               visible if visible_only else None)  # fmt: skip
            feature_map = rasterize(p["means"], p["quats"], scales, opacities, features, viewmat, K_l, w, h,
                                    eps2d=eps2d, packed=False, tile_size=16 if "tile16" in variant else LATTICE_TILE_SIZE,
                                    backend="auto")[0][0]  # fmt: skip
        pixels = torch.randint(h * w, (PIXELS,), device=render.device) if 8 * PIXELS <= h * w else (
            torch.randperm(h * w, device=render.device)[:PIXELS])  # fmt: skip
        map_rows, map_cols = pixels // w, pixels % w
        rows, cols = (map_rows, map_cols) if lattice is None else lattice.image_pixels(map_rows, map_cols)
        scale = targets(render.device)[-1]
        losses = semantic_losses_at_pixels(heads, WEIGHTS, functions, feature_map[map_rows, map_cols], rows, cols,
                                           HEIGHT, WIDTH, scale, FixedTargets(render.device), 1.0)  # fmt: skip
        loss = loss + sum(losses.values())
    loss.backward()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(
    n: int, variant: str, implementation: str, repeats: int, device: torch.device
) -> tuple[float, float, float]:
    """(median ms per step, peak MB or nan off CUDA, median host ms until the step is queued) of one variant."""
    if device.type == "cuda":
        torch.cuda.empty_cache()
    p = scene(n, device)
    heads = None
    if variant != "rgb":
        field = LanguageFieldConfig(recompute=variant.endswith("recompute"))
        for grid in field.grids.grids:
            grid.implementation = implementation
        heads = SemanticHeads(field, clip_dim=512, instance_dim=8, dino_code_dim=8, dino_dim=16,
                              decoder_hidden_dim=256, decoder_hidden_layers=3).to(device)  # fmt: skip
    aabb = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])
    viewmat, K = camera(device)
    mode = "default" if "compiled" in variant else None
    functions = (CompiledFunction(_semantic_terms, mode), CompiledFunction(_sampled_semantic_terms, mode))
    times, host_times = [], []
    for i in range(repeats + 2):
        for t in p.values():
            t.grad = None
        if heads is not None:
            heads.zero_grad(set_to_none=True)
        _sync(device)
        if i == 2 and device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        step(p, heads, aabb, variant, viewmat, K, functions)
        queued = time.perf_counter()
        _sync(device)
        if i >= 2:  # two warm-up steps: Triton compiles, gradients get allocated
            times.append(time.perf_counter() - start)
            host_times.append(queued - start)
    peak = torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else float("nan")
    if variant == "rgb" and n > 0:
        vis = visible_gaussians(p["means"], p["quats"], torch.exp(p["log_scales"]), viewmat, K, WIDTH, HEIGHT)
        print(f"visible Gaussians: {int(vis.sum())} of {n} ({vis.float().mean():.0%})")
    del p, heads
    return 1000 * sorted(times)[len(times) // 2], peak, 1000 * sorted(host_times)[len(host_times) // 2]


def main() -> None:
    global WIDTH, HEIGHT
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gaussians", type=int, nargs="+", default=[300_000], help="numbers of Gaussians")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps (median reported)")
    parser.add_argument("--device", default="cuda", help="cuda (gsplat), or cpu for a smoke test (reference)")
    parser.add_argument("--profile", action="store_true", help="profile the default joint step (CUDA)")
    parser.add_argument("--profile-variant", default="visible+lattice+compiled", help="variant --profile profiles")
    parser.add_argument("--all-variants", action="store_true", help="also the torch grid and recompute variants")
    parser.add_argument("--size", type=int, nargs=2, default=[WIDTH, HEIGHT], help="image width and height")
    args = parser.parse_args()
    WIDTH, HEIGHT = args.size
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu (reference rasterizer)"
    print(f"device: {name}; {WIDTH}x{HEIGHT}, {PIXELS} semantic pixels, authors' grids")
    # (label, variant, hash-grid implementation)
    rows = [
        ("RGB only (splatfacto's render)", "rgb", "auto"),
        ("joint, Triton grid, visible only, fused full-res render (before the lattice)", "visible", "triton"),
        ("joint, lattice render", "visible+lattice", "triton"),
        ("joint, lattice render, 16x16 tiles", "visible+lattice+tile16", "triton"),
        ("joint, lattice render, compiled losses (default)", "visible+lattice+compiled", "triton"),
        ("joint, lattice render, compiled losses, field at all Gaussians (no sync)", "all+lattice+compiled", "triton"),
    ]
    if args.all_variants:
        rows += [
            ("joint, torch reference grid, all Gaussians, fused", "all", "reference"),
            ("joint, Triton grid, all Gaussians, fused", "all", "triton"),
            ("joint, Triton grid, visible only, recompute, fused", "visible+recompute", "triton"),
        ]
    if device.type != "cuda":  # the interpreter is far too slow for a smoke test; the reference takes its place
        rows = [(label.replace("Triton", "reference"), v, "reference" if i == "triton" else i) for label, v, i in rows]
    print(f"lattice stride {auto_stride(HEIGHT, WIDTH, PIXELS)} for {PIXELS} pixels of {WIDTH}x{HEIGHT}")
    for n in args.gaussians:
        print(f"\n| {n} Gaussians | ms / step | host ms / step | peak MB |\n| --- | --- | --- | --- |")
        for label, variant, impl in rows:
            ms, peak, host = measure(n, variant, impl, args.repeats, device)
            print(f"| {label} | {ms:.2f} | {host:.2f} | {peak:.0f} |", flush=True)
    if args.profile and device.type == "cuda":
        # where the default joint step's GPU time goes
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            measure(args.gaussians[0], args.profile_variant, "triton", 2, device)
        print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=25, max_name_column_width=60))


if __name__ == "__main__":
    main()
