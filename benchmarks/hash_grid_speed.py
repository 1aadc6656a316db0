"""Hash-grid encoding forward+backward time: per-level reference vs the all-levels torch path (vs tcnn if present).

Uses the language field's grids (the authors' two 12-level grids, docs/method.md §3) at the Gaussian counts of a
trained scene. Prints a table; numbers in docs/performance.md.

    python benchmarks/hash_grid_speed.py --device cuda --points 100000 300000 1000000
"""

from __future__ import annotations

import argparse
import time

import torch

from ilov3splat_ns.fields.encoding import MultiGridConfig, MultiGridEncoding
from ilov3splat_ns.kernels.hash_grid import tcnn_available


def time_fwd_bwd(encoding: MultiGridEncoding, x: torch.Tensor, repeats: int) -> float:
    """Median seconds of one forward+backward of ``encoding`` at ``x``."""
    grad_out = torch.randn(x.shape[0], encoding.out_dim, device=x.device)
    times = []
    for i in range(repeats + 1):
        if x.is_cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        (encoding(x) * grad_out).sum().backward()
        if x.is_cuda:
            torch.cuda.synchronize()
        if i > 0:  # the first call builds per-device constants
            times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda")
    parser.add_argument("--points", type=int, nargs="+", default=[100_000, 300_000], help="numbers of points")
    parser.add_argument("--repeats", type=int, default=5, help="timed repetitions (median reported)")
    args = parser.parse_args()
    device = torch.device(args.device)
    # (implementation, chunk_size): the default chunk, and a 4x larger one for the all-levels path
    implementations = [("reference", 1 << 16), ("torch", 1 << 16), ("torch", 1 << 18)]
    implementations += [("tcnn", 1 << 16)] if device.type == "cuda" and tcnn_available() else []
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"device: {name}; grids: authors' two 12-level grids, 4 features, 2^19 entries (96-d)")
    print("| points | " + " | ".join(f"{impl} (chunk 2^{c.bit_length() - 1}) ms" for impl, c in implementations) + " |")
    print("| --- |" + " --- |" * len(implementations))
    for n in args.points:
        torch.manual_seed(0)
        x = torch.rand(n, 3, device=device)
        row = []
        for impl, chunk_size in implementations:
            config = MultiGridConfig()
            for grid in config.grids:
                grid.implementation, grid.chunk_size = impl, chunk_size
            encoding = MultiGridEncoding(config).to(device)
            row.append(1000 * time_fwd_bwd(encoding, x, args.repeats))
        print(f"| {n} | " + " | ".join(f"{t:.1f}" for t in row) + " |", flush=True)


if __name__ == "__main__":
    main()
