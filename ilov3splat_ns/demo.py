"""`ilov3splat-demo`: the README's main job, end to end on the embedded synthetic table-top scene.

Generates the scene (once), trains `ns-train ilov3splat` on it, evaluates the checkpoint with `ns-eval`, and leaves
rendered eval views and a summary under the output folder:

    OUTPUT/scene/                      the generated scene (nerfstudio format + ground truth)
    OUTPUT/runs/synthetic/ilov3splat/run/config.yml   the run (checkpoints in nerfstudio_models/)
    OUTPUT/renders/                    ns-eval's rendered eval views (ground truth | render)
    OUTPUT/eval.json                   ns-eval metrics
    OUTPUT/summary.md, summary.json    what ran, how long it took, the metrics

Every step is a separate nerfstudio command, printed before it runs, so the demo doubles as a recipe. A finished
step is not redone when the demo is run again (delete OUTPUT, or pass --overwrite, to start over).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List

import tyro

from ilov3splat_ns.data.caches import CacheError, SemanticCache
from ilov3splat_ns.data.oracle import OracleCacheConfig, build_oracle_cache
from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene
from ilov3splat_ns.utils.io import atomic_write_text


@dataclass
class DemoConfig:
    """Train and evaluate Ilov3Splat on the synthetic demo scene."""

    output_dir: Path = Path("outputs/demo")
    """Folder for the scene, the run, the renders and the summary."""
    max_num_iterations: int = 600
    """Training iterations (the CPU default trains in a few minutes)."""
    semantic_start_step: int = 200
    """Step at which the language, instance and DINO losses start."""
    seed: int = 0
    """Seed of the synthetic scene."""
    overwrite: bool = False
    """Redo every step even if its output exists."""


def _run(command: List[str], log_path: Path) -> float:
    """Run one step, echoing the command; its output goes to `log_path`. Returns seconds taken."""
    print("$ " + shlex.join(command), flush=True)
    env = dict(os.environ)
    # nerfstudio 1.1.5 checkpoints hold optimiser state that torch >= 2.6's weights-only loader refuses.
    env.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    start = time.perf_counter()
    with open(log_path, "w", encoding="utf8") as log:
        result = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    if result.returncode != 0:
        tail = log_path.read_text(encoding="utf8", errors="replace").strip().splitlines()[-15:]
        print("\n".join(tail), file=sys.stderr)
        raise SystemExit(f"error: step failed (exit {result.returncode}); full log: {log_path}")
    return time.perf_counter() - start


def run_demo(config: DemoConfig) -> Dict:
    out = config.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    timings: Dict[str, float] = {}

    scene_dir = out / "scene"
    if config.overwrite or not (scene_dir / "transforms.json").exists():
        start = time.perf_counter()
        generate_scene(SyntheticSceneConfig(seed=config.seed), scene_dir, overwrite=True)
        timings["generate_scene_s"] = time.perf_counter() - start

    try:
        SemanticCache.open(scene_dir)
    except CacheError:
        start = time.perf_counter()
        build_oracle_cache(OracleCacheConfig(data=scene_dir))  # synthetic supervision from the ground truth
        timings["oracle_cache_s"] = time.perf_counter() - start

    run_dir = out / "runs" / "synthetic" / "ilov3splat" / "run"
    checkpoints = run_dir / "nerfstudio_models"
    last_checkpoint = checkpoints / f"step-{config.max_num_iterations - 1:09d}.ckpt"
    if config.overwrite or not last_checkpoint.exists():
        train = [sys.executable, "-m", "nerfstudio.scripts.train", "ilov3splat"]
        train += ["--output-dir", str(out / "runs"), "--experiment-name", "synthetic", "--timestamp", "run"]
        train += ["--max-num-iterations", str(config.max_num_iterations), "--steps-per-save", "200"]
        train += ["--vis", "tensorboard", "--viewer.quit-on-train-completion", "True"]
        train += ["--pipeline.model.semantic-start-step", str(config.semantic_start_step)]
        train += ["--pipeline.model.instance-ramp-steps", "100"]
        # A small scene: smaller hash tables (2^15) and pixel sample keep a CPU iteration short.
        for grid in (0, 1):
            train += [f"--pipeline.model.language-field.grids.grids.{grid}.log2-hashmap-size", "15"]
        train += ["--pipeline.model.semantic-pixels", "2048"]
        # Few iterations: full resolution from the start and densification from step 100 (splatfacto's schedule
        # is tuned for 30k iterations).
        train += ["--pipeline.model.num-downscales", "0", "--pipeline.model.warmup-length", "100"]
        train += ["--pipeline.model.refine-every", "50"]
        if not config.overwrite and any(checkpoints.glob("step-*.ckpt")):
            train += ["--load-dir", str(checkpoints)]  # an interrupted run continues from its last checkpoint
        train += ["nerfstudio-data", "--data", str(scene_dir)]
        timings["train_s"] = _run(train, logs / "train.log")

    eval_json = out / "eval.json"
    evaluate = [sys.executable, "-m", "nerfstudio.scripts.eval", "--load-config", str(run_dir / "config.yml")]
    evaluate += ["--output-path", str(eval_json), "--render-output-path", str(out / "renders")]
    timings["eval_s"] = _run(evaluate, logs / "eval.log")

    metrics = json.loads(eval_json.read_text(encoding="utf8"))["results"]
    summary = {
        "scene": str(scene_dir),
        "config": str(run_dir / "config.yml"),
        "iterations": config.max_num_iterations,
        "renders": str(out / "renders"),
        "metrics": metrics,
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    lines = [
        "# Ilov3Splat demo",
        "",
        f"- scene: `{scene_dir}` (synthetic, seed {config.seed})",
        f"- run: `{run_dir / 'config.yml'}`, {config.max_num_iterations} iterations",
        f"- renders (ground truth | render): `{out / 'renders'}`",
        "",
        "| metric | value |",
        "| --- | --- |",
    ]
    lines += [f"| {name} | {value:.4g} |" for name, value in metrics.items() if isinstance(value, (int, float))]
    lines += ["", "Timings: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items())]
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nSummary: {out / 'summary.md'}")
    return summary


def entrypoint() -> None:
    run_demo(tyro.cli(DemoConfig))


if __name__ == "__main__":
    entrypoint()
