"""Where a training step's time and memory go: torch.profiler over steps of a real `ns-train` run, and the memory.

Runs `ns-train METHOD ... blender-data --data SCENE` in this process (nerfstudio's own trainer, callbacks and
writers), and around its `train_iteration` calls `--warmup` steps in, profiles `--steps` whole iterations (the
profiler steps at each `train_iteration`, so a window spans one iteration's callbacks, densification and logging
too). Prints, per iteration: host ms per top-level region, the operators with the most host (self CPU) time and the
most GPU time, the kernel launches and host-device syncs (cudaStreamSynchronize / cudaDeviceSynchronize /
blocking copies), and GPU busy vs idle time over the window (the union of kernel and copy intervals). Then one
step's peak memory beyond the steady state and the steady state by optimiser group (parameters, gradients and
Adam state).

    python benchmarks/train_step_trace.py --method ilov3splat --data /tmp/lego-400 --out trace_joint.txt \
        -- --pipeline.model.num-downscales 0 --pipeline.model.semantic-start-step 0

Meant for a CUDA machine (`benchmarks/gpu_check.sh` part `trace`); `--chrome` also writes the trace (gzipped).
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List


def gpu_busy(trace: Dict, window_us: float) -> Dict[str, float]:
    """GPU busy / idle ms over the profiled window from a chrome trace's kernel and copy events."""
    intervals = sorted((e["ts"], e["ts"] + e["dur"]) for e in trace.get("traceEvents", [])
                       if e.get("cat") in ("kernel", "gpu_memcpy", "gpu_memset") and "dur" in e)  # fmt: skip
    busy, end, gaps = 0.0, None, []
    for start, stop in intervals:
        if end is None or start > end:
            if end is not None:
                gaps.append(start - end)
            busy += stop - start
            end = stop
        elif stop > end:
            busy += stop - end
            end = stop
    gaps.sort(reverse=True)
    return {"busy_ms": busy / 1e3, "window_ms": window_us / 1e3, "kernels": len(intervals),
            "largest_gaps_ms": [round(g / 1e3, 3) for g in gaps[:8]]}  # fmt: skip


def runtime_calls(trace: Dict) -> Dict[str, int]:
    """Counts of the CUDA runtime calls that launch work or wait for the GPU."""
    counts: Dict[str, int] = {}
    for e in trace.get("traceEvents", []):
        if e.get("cat") == "cuda_runtime" or e.get("cat") == "cuda_driver":
            name = e.get("name", "")
            if any(k in name for k in ("Launch", "Synchronize", "Memcpy", "Memset", "Graph")):
                counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def memory_by_group(trainer) -> List[str]:
    """MB of parameters, gradients and optimiser state per optimiser group."""
    import torch

    rows = ["| group | params MB | grads MB | state MB |", "| --- | --- | --- | --- |"]
    for name, optimizer in trainer.optimizers.optimizers.items():
        p = g = s = 0
        for group in optimizer.param_groups:
            for param in group["params"]:
                p += param.numel() * param.element_size()
                g += param.grad.numel() * param.grad.element_size() if param.grad is not None else 0
                for value in optimizer.state.get(param, {}).values():
                    if isinstance(value, torch.Tensor) and value.is_cuda:
                        s += value.numel() * value.element_size()
        rows.append(f"| {name} | {p / 2**20:.1f} | {g / 2**20:.1f} | {s / 2**20:.1f} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="ilov3splat", help="nerfstudio method (ns-train's first argument)")
    parser.add_argument("--data", type=Path, required=True, help="blender-format scene")
    parser.add_argument("--warmup", type=int, default=120, help="iterations before the profiled window")
    parser.add_argument("--steps", type=int, default=20, help="iterations profiled")
    parser.add_argument("--out", type=Path, required=True, help="text report")
    parser.add_argument("--chrome", type=Path, default=None, help="also write the chrome trace here (.json.gz)")
    parser.add_argument("ns_args", nargs="*", help="extra ns-train flags (after --)")
    args = parser.parse_args()
    os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")

    import torch
    from nerfstudio.engine import trainer as trainer_module
    from nerfstudio.scripts import train as train_script
    from torch.profiler import ProfilerActivity, profile, schedule

    report = io.StringIO()
    state: Dict = {"calls": 0}
    total = args.warmup + args.steps + 2
    prof = profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA],
                   schedule=schedule(wait=args.warmup, warmup=2, active=args.steps, repeat=1))  # fmt: skip
    original = trainer_module.Trainer.train_iteration

    def train_iteration(self, step: int):
        if state["calls"] == 0:
            prof.start()
        elif state["calls"] <= total:
            prof.step()  # the window spans from one train_iteration to the next: callbacks and logging included
        if state["calls"] == args.warmup + 2:
            state["t0"] = time.perf_counter()
        elif state["calls"] == args.warmup + 2 + args.steps and not torch.cuda.is_available():
            state["wall_ms"] = 1e3 * (time.perf_counter() - state["t0"]) / args.steps
            prof.stop()
        if state["calls"] == args.warmup + 2 + args.steps and torch.cuda.is_available():
            torch.cuda.synchronize()
            state["wall_ms"] = 1e3 * (time.perf_counter() - state["t0"]) / args.steps
            prof.stop()
            # one step's peak beyond what the run holds between steps
            torch.cuda.synchronize()
            steady = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
            result = original(self, step)
            torch.cuda.synchronize()
            # by group now, while the step's gradients exist (the model frees them right after the iteration)
            state["memory"] = (steady, torch.cuda.max_memory_allocated(), memory_by_group(self))
            state["calls"] += 1
            return result
        state["calls"] += 1
        return original(self, step)

    trainer_module.Trainer.train_iteration = train_iteration  # type: ignore[method-assign]
    iterations = args.warmup + args.steps + 8
    sys.argv = ["ns-train", args.method, "--vis", "tensorboard", "--viewer.quit-on-train-completion", "True",
                "--max-num-iterations", str(iterations), "--steps-per-save", str(10 * iterations),
                "--output-dir", tempfile.mkdtemp(), "--logging.steps-per-log", "100", *args.ns_args,
                "blender-data", "--data", str(args.data)]  # fmt: skip
    train_script.entrypoint()

    n = max(args.steps, 1)
    print(f"== {args.method} {' '.join(args.ns_args)}: {args.steps} iterations profiled after {args.warmup}",
          file=report)  # fmt: skip
    print(f"wall ms / iteration (synchronised over the window): {state.get('wall_ms', float('nan')):.2f}", file=report)
    averages = prof.key_averages()
    for title, key in (("host (self CPU) time", "self_cpu_time_total"), ("GPU time", "self_device_time_total")):
        print(f"\nby {title}, ms / iteration (top 40)", file=report)
        print("| op | calls/it | self CPU ms/it | CPU total ms/it | GPU ms/it |\n| --- | --- | --- | --- | --- |",
              file=report)  # fmt: skip
        rows = sorted(averages, key=lambda a: -getattr(a, key, 0.0))[:40]
        for a in rows:
            gpu = getattr(a, "self_device_time_total", 0.0)
            print(f"| {a.key[:90]} | {a.count / n:.1f} | {a.self_cpu_time_total / 1e3 / n:.3f} | "
                  f"{a.cpu_time_total / 1e3 / n:.3f} | {gpu / 1e3 / n:.3f} |", file=report)  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "trace.json"
        prof.export_chrome_trace(str(path))
        trace = json.loads(path.read_text())
        if args.chrome is not None:
            with gzip.open(args.chrome, "wt") as f:
                json.dump(trace, f)
    events = [e for e in trace.get("traceEvents", []) if "ts" in e and "dur" in e]
    window = (max(e["ts"] + e["dur"] for e in events) - min(e["ts"] for e in events)) if events else 0.0
    busy = gpu_busy(trace, window)
    print(f"\nGPU over the window: busy {busy['busy_ms'] / n:.2f} ms / iteration of {busy['window_ms'] / n:.2f} ms; "
          f"{busy['kernels'] / n:.0f} kernels+copies / iteration; largest idle gaps (ms) {busy['largest_gaps_ms']}",
          file=report)  # fmt: skip
    print("CUDA runtime calls / iteration: " + ", ".join(f"{k} {v / n:.1f}" for k, v in runtime_calls(trace).items()),
          file=report)  # fmt: skip
    if "memory" in state:
        steady, peak, groups = state["memory"]
        print(f"\nmemory: steady {steady / 2**20:.0f} MB between steps, one step's peak {peak / 2**20:.0f} MB "
              f"(+{(peak - steady) / 2**20:.0f} MB in the step)", file=report)  # fmt: skip
        print("\n".join(groups), file=report)
    text = report.getvalue()
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
