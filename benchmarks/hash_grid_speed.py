"""Hash-grid encoding forward+backward time and peak memory: the torch reference, the Triton kernels (CUDA), and tcnn
if present.

Uses the language field's grids (the authors' two 12-level grids, docs/method.md §3) at the Gaussian counts of a
trained scene, gradients to the tables and to the positions (as the language field needs). Prints a table; numbers
in docs/performance.md. Peak memory is the CUDA allocator's peak during the timed passes minus what was allocated
before (tables and their gradient excluded).

    python benchmarks/hash_grid_speed.py --device cuda --points 300000 1000000
"""

from __future__ import annotations

import argparse
import time

import torch

from ilov3splat_ns.fields.encoding import MultiGridConfig, MultiGridEncoding
from ilov3splat_ns.kernels.hash_grid import tcnn_available
from ilov3splat_ns.kernels.hash_grid_triton import triton_available


def time_fwd_bwd(encoding: MultiGridEncoding, x: torch.Tensor, repeats: int) -> tuple[float, float]:
    """(median seconds of one forward+backward of ``encoding`` at ``x``, peak extra MB on CUDA or nan)."""
    x = x.clone().requires_grad_(True)
    grad_out = torch.randn(x.shape[0], encoding.out_dim, device=x.device)
    times, peak = [], float("nan")
    for i in range(repeats + 1):
        if x.is_cuda:
            torch.cuda.synchronize()
            if i == 1:
                base = torch.cuda.memory_allocated()
                torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        out = encoding(x)
        out.backward(grad_out)
        del out
        if x.is_cuda:
            torch.cuda.synchronize()
        if i > 0:  # the first call builds per-device constants (and compiles the Triton kernels)
            times.append(time.perf_counter() - start)
    if x.is_cuda:
        peak = (torch.cuda.max_memory_allocated() - base) / 2**20
    return sorted(times)[len(times) // 2], peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda")
    parser.add_argument("--points", type=int, nargs="+", default=[100_000, 300_000], help="numbers of points")
    parser.add_argument("--repeats", type=int, default=5, help="timed repetitions (median reported)")
    parser.add_argument("--skip-reference", action="store_true", help="leave out the slow torch reference")
    args = parser.parse_args()
    device = torch.device(args.device)
    # (implementation, chunk_size)
    implementations = [] if args.skip_reference else [("reference", 1 << 16)]
    implementations += [("triton", 0)] if device.type == "cuda" and triton_available(device) else []
    implementations += [("tcnn", 1 << 16)] if device.type == "cuda" and tcnn_available() else []
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"device: {name}; grids: authors' two 12-level grids, 4 features, 2^19 entries (96-d)")
    names = [impl if impl != "reference" else f"{impl} (chunk 2^{c.bit_length() - 1})" for impl, c in implementations]
    print("fwd+bwd ms (peak extra MB)")
    print("| points | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(implementations))
    for n in args.points:
        torch.manual_seed(0)
        x = torch.rand(n, 3, device=device)
        row = []
        for impl, chunk_size in implementations:
            config = MultiGridConfig()
            for grid in config.grids:
                grid.implementation, grid.chunk_size = impl, max(chunk_size, 1)
            encoding = MultiGridEncoding(config).to(device)
            seconds, peak_mb = time_fwd_bwd(encoding, x, args.repeats)
            row.append(f"{1000 * seconds:.2f} ({peak_mb:.0f})")
            del encoding
            if device.type == "cuda":
                torch.cuda.empty_cache()
        print(f"| {n} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
