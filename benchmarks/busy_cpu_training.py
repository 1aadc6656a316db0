"""The demo's training on a busy CPU: seconds per step with and without a competing CPU-bound process.

Runs the demo's own `ns-train ilov3splat-short` command (`ilov3splat_ns.demo.train_command`: the demo scene, 20 views
128x96, joint model from --semantic-start-step) for a few iterations per case and reads the per-step times from the
run's progress log (RUN/progress.jsonl: nerfstudio's iteration time, a running average), then prints the median over
the steps after --skip. Cases (each with and without one `python -c "while True: pass"` beside it):

    old:     OMP_NUM_THREADS = all available cores, OMP_WAIT_POLICY unset (torch's default, spinning waits)
    policy:  the thread policy of ilov3splat_ns.utils.threads (passive waiting, threads from the idle cores)
    passive-all: all cores with passive waiting (what the policy picked on an idle machine before a competitor came)

    python benchmarks/busy_cpu_training.py [--iterations 30] [--skip 12] [--cases old,policy,passive-all] [--out /tmp/busy]

Keep it short on a shared machine: every case trains once; the competitor runs only during its case.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ilov3splat_ns.demo import DEMO_METHOD, DemoConfig, train_command  # noqa: E402
from ilov3splat_ns.formats.cache_layout import CacheError  # noqa: E402
from ilov3splat_ns.formats.cache_reader import SemanticCache  # noqa: E402
from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache  # noqa: E402
from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene  # noqa: E402
from ilov3splat_ns.utils.progress import PROGRESS_FILE, read_new_records  # noqa: E402
from ilov3splat_ns.utils.threads import available_cores, busy_cores, thread_env  # noqa: E402


def case_env(case: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    if case == "old":
        return dict(env, OMP_NUM_THREADS=str(available_cores()))
    if case == "passive-all":  # the policy's choice on an idle machine when a competitor starts later
        return dict(env, OMP_NUM_THREADS=str(available_cores()), OMP_WAIT_POLICY="PASSIVE")
    return thread_env(None, env)


def run_case(case: str, competitor: bool, scene: Path, out: Path, iterations: int, skip: int) -> dict:
    folder = out / f"{case}-{'busy' if competitor else 'quiet'}"
    shutil.rmtree(folder, ignore_errors=True)  # a fresh run, not a resumed one
    run_dir = folder / "runs" / "synthetic" / DEMO_METHOD / "run"
    config = DemoConfig(output_dir=folder, max_num_iterations=iterations, semantic_start_step=min(10, iterations))
    env = case_env(case)
    load_before = busy_cores()
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if competitor else None
    try:
        start = time.perf_counter()
        command = train_command(config, folder, scene, run_dir / "nerfstudio_models")
        with open(out / f"{folder.name}.log", "w") as log:
            subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env, check=True)
        wall = time.perf_counter() - start
    finally:
        if spinner is not None:
            spinner.terminate()
            spinner.wait()
    records, _ = read_new_records(run_dir / PROGRESS_FILE, 0)
    steps = [r["iter_s"] for r in records if r["step"] >= skip]
    return {
        "case": case,
        "competitor": competitor,
        "OMP_NUM_THREADS": env["OMP_NUM_THREADS"],
        "OMP_WAIT_POLICY": env.get("OMP_WAIT_POLICY", "(unset)"),
        "load_1min_before": round(load_before, 2),
        "median_s_per_step": round(statistics.median(steps), 3) if steps else None,
        "steps_measured": len(steps),
        "wall_s": round(wall, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--skip", type=int, default=12, help="steps left out of the median (start-up, RGB-only)")
    parser.add_argument("--cases", default="old,policy")
    parser.add_argument("--competitor", default="no,yes", help="no, yes or both (no,yes)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/ilov3splat-busy-cpu"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    scene = args.out / "scene"
    if not (scene / "transforms.json").exists():
        generate_scene(SyntheticSceneConfig(seed=0), scene, overwrite=True)
    try:
        SemanticCache.open(scene)
    except CacheError:
        build_oracle_cache(OracleCacheConfig(data=scene))
    results = []
    for case in args.cases.split(","):
        for competitor in args.competitor.split(","):
            result = run_case(case, competitor == "yes", scene, args.out, args.iterations, args.skip)
            print(json.dumps(result), flush=True)
            results.append(result)
    print(json.dumps({"cores": available_cores(), "results": results}, indent=2))


if __name__ == "__main__":
    main()
