"""ilov3splat vs splatfacto on the same scene and iteration count: test PSNR, ms/iteration, peak GPU memory.

Runs `ns-train <method> ... blender-data --data LEGO` then `ns-eval` for each method, one after the other in the
same process tree (same GPU), and reads nerfstudio's own logged "Train Iter (time)" and "GPU Memory (MB)" scalars
from the tensorboard event files. Prints a table and writes JSON.

    python benchmarks/lego_vs_splatfacto.py --data ../shared/data/lego-400 --iterations 7000 --out results.json

Meant for a CUDA machine (see docs/performance.md for measured numbers); `--methods` picks a subset.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

from ilov3splat_ns.utils.io import atomic_write_text


def _scalars(run_dir: Path, tag: str) -> List[float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    values: List[float] = []
    for events in sorted(run_dir.glob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        if tag in accumulator.Tags().get("scalars", []):
            values += [event.value for event in accumulator.Scalars(tag)]
    return values


def run_method(spec: str, data: Path, iterations: int, output_dir: Path, log_dir: Path, extra: str = "",
               profile: bool = False) -> Dict:  # fmt: skip
    """Trains and evaluates one ``METHOD[:LABEL]`` (the label names the run, so one method can run twice).

    ``profile``: train under cProfile instead (host time per Python function, written as LOG_DIR/profile_LABEL.txt),
    no evaluation; cProfile slows Python-heavy code, so such a run's step times are not comparable."""
    method, _, label = spec.partition(":")
    label = label or method
    env = dict(os.environ, TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD="1", PYTHONUNBUFFERED="1")
    stats = log_dir / f"profile_{label}.pstats"
    python = [sys.executable, "-m", "cProfile", "-o", str(stats)] if profile else [sys.executable]
    train = [*python, "-m", "nerfstudio.scripts.train", method, "--vis", "tensorboard"]
    train += ["--viewer.quit-on-train-completion", "True", "--max-num-iterations", str(iterations)]
    train += ["--steps-per-save", str(iterations), "--output-dir", str(output_dir), "--experiment-name", "bench"]
    train += ["--timestamp", label, "--logging.steps-per-log", "100", *shlex.split(extra)]
    train += ["blender-data", "--data", str(data)]
    start = time.perf_counter()
    with open(log_dir / f"train_{label}.log", "w") as log:
        subprocess.run(train, stdout=log, stderr=subprocess.STDOUT, env=env, check=True)
    wall = time.perf_counter() - start
    run_dir = output_dir / "bench" / method / label
    if profile:
        text = host_profile(stats, iterations)
        atomic_write_text(log_dir / f"profile_{label}.txt", text)
        print(f"--- {spec}: host time per iteration by function (cProfile, {iterations} iterations)\n{text}")
        return {"method": spec, "iterations": iterations, "train_wall_s": wall, "profile": str(stats)}
    eval_json = log_dir / f"eval_{label}.json"
    with open(log_dir / f"eval_{label}.log", "w") as log:
        evaluate = [sys.executable, "-m", "nerfstudio.scripts.eval", "--load-config", str(run_dir / "config.yml")]
        subprocess.run(evaluate + ["--output-path", str(eval_json)], stdout=log, stderr=subprocess.STDOUT, env=env,
                       check=True)  # fmt: skip
    metrics = json.loads(eval_json.read_text())["results"]
    # "Train Iter (time)" is logged in seconds, averaged over the steps since the previous log; skip the first
    # logs, which include start-up and compilation.
    iteration_s = _scalars(run_dir, "Train Iter (time)")
    steady = iteration_s[len(iteration_s) // 10 :] or iteration_s
    memory_mb = _scalars(run_dir, "GPU Memory (MB)")
    return {
        "method": spec,
        "iterations": iterations,
        "test_psnr": metrics["psnr"],
        "test_ssim": metrics["ssim"],
        "ms_per_iteration": 1000.0 * sum(steady) / max(len(steady), 1),
        "peak_gpu_memory_mb": max(memory_mb) if memory_mb else None,
        "train_wall_s": wall,
    }


def host_profile(stats_path: Path, iterations: int, top: int = 45) -> str:
    """Host ms per iteration of the functions the training loop calls (about once per iteration or more), by
    cumulative and by own time. Under cProfile, so Python-heavy functions are inflated."""
    import io
    import pstats

    stats = pstats.Stats(str(stats_path))
    rows = []
    for (filename, line, name), (_, calls, own, cumulative, _) in stats.stats.items():  # type: ignore[attr-defined]
        # Functions of the training loop: called about once per iteration or more; not the import machinery.
        if calls < 0.5 * iterations or filename.startswith("<frozen") or filename.endswith("inspect.py"):
            continue
        short = "/".join(Path(filename).parts[-2:])
        rows.append((cumulative, own, calls, f"{short}:{line}({name})"))
    out = io.StringIO()
    per = 1e3 / max(iterations, 1)
    for title, key in (("cumulative", 0), ("own", 1)):
        out.write(f"by {title} time (whole run, divided by the iterations)\n")
        out.write("| cumulative ms/iter | own ms/iter | calls/iter | function |\n| --- | --- | --- | --- |\n")
        for row in sorted(rows, key=lambda r: -r[key])[:top]:
            out.write(f"| {row[0] * per:.3f} | {row[1] * per:.3f} | {row[2] / max(iterations, 1):.1f} | {row[3]} |\n")
        out.write("\n")
    return out.getvalue()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data/lego-400"), help="blender-format scene")
    parser.add_argument("--iterations", type=int, default=7000, help="training iterations per method")
    parser.add_argument("--methods", nargs="+", default=["splatfacto", "ilov3splat"], help="METHOD or METHOD:LABEL")
    parser.add_argument("--extra-args", nargs="*", default=[], help="METHOD[:LABEL]='ns-train flags'")
    parser.add_argument("--output-dir", type=Path, default=Path("/tmp/bench_outputs"), help="nerfstudio runs")
    parser.add_argument("--out", type=Path, default=Path("lego_vs_splatfacto.json"), help="JSON results")
    parser.add_argument("--profile", action="store_true", help="train under cProfile: host ms per function, no eval")
    args = parser.parse_args()
    if not (args.data / "transforms_train.json").exists():
        raise SystemExit(f"error: {args.data} is not a blender-format scene (no transforms_train.json); pass --data")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    extra = dict(item.split("=", 1) for item in args.extra_args)
    import torch

    report = {"device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu", "results": []}
    for spec in args.methods:
        try:
            result = run_method(spec, args.data, args.iterations, args.output_dir, args.out.parent, extra.get(spec, ""),
                                args.profile)  # fmt: skip
        except subprocess.CalledProcessError as error:  # keep the other methods' numbers; the log says why
            result = {"method": spec, "error": f"{error.cmd[2]} exited {error.returncode}; see its log beside --out"}
        result["extra_args"] = extra.get(spec, "")
        report["results"].append(result)
        atomic_write_text(args.out, json.dumps(report, indent=2))  # after each method: a stopped run keeps the rest
    print(f"device: {report['device']}")
    print("| method | test PSNR | ms/iter | peak GPU MB | train wall s |")
    print("| --- | --- | --- | --- | --- |")
    for r in report["results"]:
        if "profile" in r:
            print(f"| {r['method']} | profiled | | | {r['train_wall_s']:.0f} |")
            continue
        if "error" in r:
            print(f"| {r['method']} | failed: {r['error']} | | | |")
            continue
        print(f"| {r['method']} | {r['test_psnr']:.2f} | {r['ms_per_iteration']:.2f} | {r['peak_gpu_memory_mb']} "
              f"| {r['train_wall_s']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
