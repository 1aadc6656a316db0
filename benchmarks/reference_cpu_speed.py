"""Forward and forward+backward time of the pure-PyTorch reference rasterizer on the CPU.

Scene: N Gaussians (default 20k) spread uniformly over the view frustum of one 128x128 pinhole camera
(fx = fy = 128) at depths 2..6, random rotations, per-axis scales chosen so that the projected 3-sigma radii are
log-uniform in 2..15 px (times 0.6..1.4 per axis), opacities uniform in 0.05..0.95, RGB colours (or SH degree 3
with --sh-degree 3). Loss = squared error of RGB and alpha against random targets; absgrad on (as splatfacto's
strategy may use it).
Prints median and minimum over --repeats after one warm-up run (on a shared CPU the minimum is the least
disturbed measurement).

    python benchmarks/reference_cpu_speed.py [--gaussians 20000] [--size 128] [--repeats 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ilov3splat_ns.kernels.reference_rasterizer import reference_rasterization  # noqa: E402


def make_scene(n: int, size: int, sh_degree: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    focal = float(size)
    z = 2.0 + 4.0 * torch.rand(n, generator=g)
    half = 0.5 * size / focal
    x = (torch.rand(n, generator=g) * 2 - 1) * half * z
    y = (torch.rand(n, generator=g) * 2 - 1) * half * z
    means = torch.stack([x, y, z], dim=-1)
    radius_px = torch.exp(math.log(2.0) + (math.log(15.0) - math.log(2.0)) * torch.rand(n, generator=g))
    sigma = radius_px / 3.0 * z / focal
    scales = sigma[:, None] * (0.6 + 0.8 * torch.rand(n, 3, generator=g))
    quats = torch.randn(n, 4, generator=g)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=g)
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g)
    else:
        colors = 0.3 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g)
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])[None]
    return means, quats, scales, opacities, colors, viewmats, Ks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gaussians", type=int, default=20000)
    parser.add_argument("--size", type=int, default=128, help="image width = height")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sh-degree", type=int, default=None)
    parser.add_argument("--channels", type=int, default=None, help="render this many plain channels instead of RGB")
    args = parser.parse_args()
    if args.gaussians <= 0 or args.size <= 0 or args.repeats <= 0:
        print("reference_cpu_speed.py: --gaussians, --size and --repeats must be positive", file=sys.stderr)
        sys.exit(2)
    torch.set_num_threads(args.threads)
    means, quats, scales, opacities, colors, viewmats, Ks = make_scene(args.gaussians, args.size, args.sh_degree)
    if args.channels is not None:
        colors = torch.rand(args.gaussians, args.channels, generator=torch.Generator().manual_seed(1))
    params = [t.requires_grad_(True) for t in (means, quats, scales, opacities, colors)]
    target = torch.rand(1, args.size, args.size, colors.shape[-1] if args.sh_degree is None else 3)
    target_alpha = torch.rand(1, args.size, args.size, 1)

    def render():
        return reference_rasterization(
            *params, viewmats, Ks, args.size, args.size, sh_degree=args.sh_degree, packed=False, absgrad=True
        )

    fwd_ms, total_ms = [], []
    for i in range(args.repeats + 1):
        with torch.no_grad():
            t0 = time.perf_counter()
            render()
            t1 = time.perf_counter()
        for p in params:
            p.grad = None
        t2 = time.perf_counter()
        rgb, alpha, meta = render()
        meta["means2d"].retain_grad()
        loss = ((rgb - target) ** 2).mean() + ((alpha - target_alpha) ** 2).mean()
        loss.backward()
        t3 = time.perf_counter()
        if i > 0:  # first round warms up allocator and caches
            fwd_ms.append(1000 * (t1 - t0))
            total_ms.append(1000 * (t3 - t2))
    visible = int((meta["radii"] > 0).sum())
    radii = meta["radii"][meta["radii"] > 0].float()
    result = {
        "gaussians": args.gaussians,
        "visible": visible,
        "image": f"{args.size}x{args.size}",
        "channels": int(rgb.shape[-1]),
        "threads": torch.get_num_threads(),
        "median_radius_px": float(radii.median()),
        "mean_alpha": float(alpha.detach().mean()),
        "subtile_intersections": int(meta["n_isects"]),
        "forward_ms_median": statistics.median(fwd_ms),
        "forward_ms_min": min(fwd_ms),
        "forward_backward_ms_median": statistics.median(total_ms),
        "forward_backward_ms_min": min(total_ms),  # the CPU is shared: the minimum is the least disturbed run
        "forward_backward_ms_all": [round(t, 1) for t in total_ms],
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
