"""`ilov3splat-demo`: the README's main job, end to end on the embedded synthetic table-top scene.

Generates the scene and its oracle semantic cache (once), trains `ns-train ilov3splat-short` (the method's short CPU
variant) on it, evaluates the checkpoint with `ns-eval`, decodes instances, answers a text query and scores instance
segmentation and text selection against the ground truth, leaving under the output folder:

    OUTPUT/scene/                      the generated scene (nerfstudio format + ground truth)
    OUTPUT/runs/synthetic/ilov3splat-short/run/config.yml  the run (checkpoints in nerfstudio_models/)
    OUTPUT/renders/                    ns-eval's rendered eval views (ground truth | render)
    OUTPUT/eval.json                   ns-eval metrics
    OUTPUT/query/                      the queries' summary.json, <query>.ply and per-view masks <query>/<view>.png
    OUTPUT/eval_instances.json, eval_selection.json   instance and text-selection scores
    OUTPUT/summary.md, summary.json    what ran, how long it took, the metrics
    OUTPUT/logs/<step>.log             each step's full output; RUN/progress.jsonl the training's per-step progress

Every step is a separate nerfstudio command, printed before it runs, so the demo doubles as a recipe; training shows
a live progress line (step, loss, elapsed, remaining). Every step runs with passive OpenMP waiting and threads from
the idle cores (`--threads` to choose), so a busy machine slows it down instead of stalling it. A finished step is not
redone when the demo is run again (delete OUTPUT, or pass --overwrite, to start over).
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.evaluation.metrics import format_score
from ilov3splat_ns.formats.cache_layout import CacheError
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.losses import check_semantic_schedule
from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
from ilov3splat_ns.synthetic.scene import SCENE_MARKER, SyntheticSceneConfig, generate_scene
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.io import atomic_write_text, check_output_dir
from ilov3splat_ns.utils.progress import PROGRESS_FILE, follow_progress, format_progress
from ilov3splat_ns.utils.threads import apply_thread_policy, thread_env

DEMO_METHOD = "ilov3splat-short"
"""The demo trains nerfstudio's registered short CPU variant (`ilov3splat_config.ilov3splat_short_trainer_config`)."""


@dataclass
class DemoConfig:
    """Train and evaluate Ilov3Splat on the synthetic demo scene."""

    output_dir: Path = Path("outputs/demo")
    """Folder for the scene, the run, the renders and the summary."""
    max_num_iterations: int = 600
    """Training iterations (the CPU default trains in a few minutes)."""
    semantic_start_step: int = 200
    """Step at which the language, instance and DINO losses start."""
    queries: Tuple[str, ...] = ("red ball", "ball", "table", "a banana")
    """Text queries run on the trained scene (two red balls, no other ball, a table, no banana). Any text works: the
    synthetic scene's oracle text encoder embeds words and their synonyms compositionally (not CLIP)."""
    threads: int = 0
    """CPU threads of every step (0: the idle cores, from the CPU affinity and the load average; see
    docs/performance.md). An OMP_NUM_THREADS in the environment is kept unless this is set."""
    seed: int = 0
    """Seed of the synthetic scene."""
    overwrite: bool = False
    """Redo every step even if its output exists."""


def _run(command: List[str], log_path: Path, threads: int = 0, progress: Optional[Path] = None) -> float:
    """Run one step, echoing the command; its output goes to `log_path`. Returns seconds taken.

    Args:
        threads: OMP_NUM_THREADS of the step (0: chosen from the idle cores); the OpenMP wait policy is passive.
        progress: a training progress log (`utils.progress`) to show live while the step runs.
    """
    env = thread_env(threads or None)
    print(f"$ {shlex.join(command)}    # {env['OMP_NUM_THREADS']} thread(s), log: {log_path}", flush=True)
    start = time.perf_counter()
    with open(log_path, "w", encoding="utf8") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            if progress is not None:
                _show_progress(progress, process)
            returncode = process.wait()
        except BaseException:  # Ctrl-C: stop the step too
            process.terminate()
            process.wait()
            raise
    if returncode != 0:
        tail = log_path.read_text(encoding="utf8", errors="replace").strip().splitlines()[-15:]
        print("\n".join(tail), file=sys.stderr)
        raise SystemExit(f"error: step failed (exit {returncode}); full log: {log_path}")
    return time.perf_counter() - start


def _show_progress(path: Path, process: subprocess.Popen) -> None:
    """One live progress line per training step (rewritten in place on a terminal; every 10 % otherwise)."""
    live = sys.stdout.isatty()
    last_decile = -1
    record = None
    for record in follow_progress(path, process):
        line = format_progress(record)
        if live:
            print("\r  " + line + "\033[K", end="", flush=True)
        else:
            decile = (10 * (record["step"] + 1)) // max(1, record["end_step"])
            if decile != last_decile:
                print("  " + line, flush=True)
                last_decile = decile
    if live and record is not None:
        print(flush=True)


def train_command(config: DemoConfig, out: Path, scene_dir: Path, checkpoints: Path) -> List[str]:
    """The demo's `ns-train ilov3splat-short` command line (continuing from the last checkpoint in `checkpoints`)."""
    train = [sys.executable, "-m", "nerfstudio.scripts.train", DEMO_METHOD]
    train += ["--output-dir", str(out / "runs"), "--experiment-name", "synthetic", "--timestamp", "run"]
    saved = sorted(checkpoints.glob("step-*.ckpt")) if not config.overwrite else []
    # nerfstudio resumes at the saved step + 1 and then runs --max-num-iterations more steps.
    done = int(saved[-1].stem.split("-")[1]) + 1 if saved else 0
    train += ["--max-num-iterations", str(config.max_num_iterations - done), "--steps-per-save", "200"]
    train += ["--vis", "tensorboard", "--viewer.quit-on-train-completion", "True"]
    train += ["--logging.steps-per-log", "1"]  # a progress line (RUN/progress.jsonl) every step
    train += ["--pipeline.model.semantic-start-step", str(config.semantic_start_step)]
    if saved:
        train += ["--load-dir", str(checkpoints)]  # an interrupted run continues from its last checkpoint
    train += ["nerfstudio-data", "--data", str(scene_dir)]
    return train


def _existing_scene_seed(scene_dir: Path) -> Optional[int]:
    """The seed an earlier demo generated OUTPUT/scene with (None when there is no readable record)."""
    try:
        seed = json.loads((scene_dir / SCENE_MARKER).read_text(encoding="utf8"))["config"]["seed"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return int(seed) if isinstance(seed, int) else None


def run_demo(config: DemoConfig) -> Dict:
    check_semantic_schedule(config.max_num_iterations, config.semantic_start_step, start_flag="--semantic-start-step")
    apply_thread_policy(config.threads or None)  # this process generates the scene and its cache
    out = config.output_dir.resolve()
    check_output_dir(out, expected_bytes=50 * 2**20)  # scene, run and renders: a few tens of MB
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    timings: Dict[str, float] = {}

    scene_dir = out / "scene"
    seed = _existing_scene_seed(scene_dir)
    if not config.overwrite and (scene_dir / "transforms.json").exists() and seed is not None and seed != config.seed:
        # The existing scene and run were made with another seed: reporting the new one would be wrong.
        raise Ilov3SplatError(f"--seed {config.seed}: {scene_dir} was generated with seed {seed} (and the run "
                              f"trained on it); pass --overwrite to start over with seed {config.seed}, or another "
                              f"--output-dir")  # fmt: skip
    if config.overwrite or not (scene_dir / "transforms.json").exists():
        start = time.perf_counter()
        generate_scene(SyntheticSceneConfig(seed=config.seed), scene_dir, overwrite=True)
        timings["generate_scene_s"] = time.perf_counter() - start

    try:
        SemanticCache.open(scene_dir)
    except CacheError:
        start = time.perf_counter()
        # synthetic supervision from the ground truth
        build_oracle_cache(OracleCacheConfig(data=scene_dir, overwrite=config.overwrite))
        timings["oracle_cache_s"] = time.perf_counter() - start

    run_dir = out / "runs" / "synthetic" / DEMO_METHOD / "run"
    progress = run_dir / PROGRESS_FILE
    checkpoints = run_dir / "nerfstudio_models"
    last_checkpoint = checkpoints / f"step-{config.max_num_iterations - 1:09d}.ckpt"
    if config.overwrite or not last_checkpoint.exists():
        train = train_command(config, out, scene_dir, checkpoints)
        timings["train_s"] = _run(train, logs / "train.log", config.threads, progress=progress)

    eval_json = out / "eval.json"
    evaluate = [sys.executable, "-m", "nerfstudio.scripts.eval", "--load-config", str(run_dir / "config.yml")]
    evaluate += ["--output-path", str(eval_json), "--render-output-path", str(out / "renders")]
    timings["eval_s"] = _run(evaluate, logs / "eval.log", config.threads)

    metrics = json.loads(eval_json.read_text(encoding="utf8"))["results"]

    # Instances and the text queries: "red ball" and "ball" must both come back as the two red balls.
    config_yml = str(run_dir / "config.yml")
    tools = [sys.executable, "-m", "ilov3splat_ns.evaluation.cli"]
    query = [
        sys.executable,
        "-m",
        "ilov3splat_ns.query_cli",
        "--load-config",
        config_yml,
        "--output-dir",
        str(out / "query"),
        *config.queries,
    ]
    timings["query_s"] = _run(query, logs / "query.log", config.threads)
    timings["eval_instances_s"] = _run(tools + ["eval-instances", "--load-config", config_yml,
                                                "--output-path", str(out / "eval_instances.json")],
                                       logs / "eval_instances.log", config.threads)  # fmt: skip
    timings["eval_selection_s"] = _run(tools + ["eval-selection", "--load-config", config_yml,
                                                "--output-path", str(out / "eval_selection.json")],
                                       logs / "eval_selection.log", config.threads)  # fmt: skip
    query_summaries = json.loads((out / "query" / "summary.json").read_text(encoding="utf8"))["queries"]
    instances = json.loads((out / "eval_instances.json").read_text(encoding="utf8"))
    selection = json.loads((out / "eval_selection.json").read_text(encoding="utf8"))
    summary = {
        "scene": str(scene_dir),
        "config": str(run_dir / "config.yml"),
        "iterations": config.max_num_iterations,
        "threads": int(thread_env(config.threads or None)["OMP_NUM_THREADS"]),
        "renders": str(out / "renders"),
        "metrics": metrics,
        "queries": query_summaries,
        "instance_segmentation": {
            k: instances.get(k) for k in ("miou", "macc", "num_predicted", "num_gt", "precision", "worst_instance")
        },  # fmt: skip
        "text_selection": {
            "miou": selection["miou"],
            "macc": selection["macc"],
            "counts": selection.get("counts"),
            "count_right": selection.get("count_right"),
            "per_category": selection["per_category"],
            "per_view": selection.get("per_view"),
            "worst_view": selection.get("worst_view"),
        },
        "logs": {path.stem: str(path) for path in sorted(logs.glob("*.log"))} | {"progress": str(progress)},
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    lines = [
        "# Ilov3Splat demo",
        "",
        f"- scene: `{scene_dir}` (synthetic, seed {config.seed})",
        f"- run: `{run_dir / 'config.yml'}`, {config.max_num_iterations} iterations",
        f"- renders (ground truth | render): `{out / 'renders'}`",
        f"- logs: `{logs}` (one per step), training progress `{progress}`",
        "",
        "| metric | value |",
        "| --- | --- |",
    ]
    lines += [f"| {name} | {metrics[name]:.4g} |" for name in ("psnr", "ssim") if name in metrics]
    if "per_view" in metrics:
        lines.append(f"| PSNR per eval view (worst: {metrics['psnr_min_view']}) | "
                     + ", ".join(f"{v}: {m['psnr']:.4g}" for v, m in metrics["per_view"].items()) + " |")  # fmt: skip
    lines += [
        f"| instance segmentation mIoU / mAcc@0.25 (3D, vs gt_points; {instances['num_predicted']} predicted, "
        f"{instances['num_gt']} GT instances) | {format_score(instances['miou'])} / {format_score(instances['macc'])} |",
        f"| text selection mIoU / mAcc@0.25 (eval views, one query per category) | {format_score(selection['miou'])} "
        f"/ {format_score(selection['macc'])} |",
    ]
    if instances.get("precision") is not None:
        lines.append("| predicted-instance precision @0.25 / @0.5 (one-to-one with GT; the table is background, not "
                     f"scored), worst GT instance IoU | {format_score(instances['precision']['0.25'])} / "
                     f"{format_score(instances['precision']['0.5'])}, "
                     f"{format_score(instances['worst_instance']['iou'])} |")  # fmt: skip
    if selection.get("counts") is not None:
        lines.append("| text queries answering the GT instance count | "
                     f"{sum(not v['error'] for v in selection['counts'].values())} / {len(selection['counts'])} ("
                     + ", ".join(f"{c} {v['predicted']}/{v['gt']}" for c, v in selection["counts"].items()) + ") |")  # fmt: skip
    if selection.get("worst_view"):
        lines.append(f"| text selection mIoU per eval view (worst: {selection['worst_view']['view']}) | "
                     + ", ".join(f"{v}: {format_score(m)}" for v, m in selection["per_view"].items()) + " |")  # fmt: skip
    lines += [
        "",
        "Text queries (SYNTHETIC oracle text encoder: words and synonyms hashed, not CLIP); masks of the eval views "
        f"and the selected Gaussians (PLY) in `{out / 'query'}`:",
    ]
    for entry in query_summaries:
        lines.append(f"- {entry['query']!r}: {len(entry['instances'])} instance(s)" if entry["instances"] else
                     f"- {entry['query']!r}: no match")  # fmt: skip
        lines += [f"  - #{i['id']}: {i['num_gaussians']} Gaussians, score {format_score(i['score'])}, centroid "
                  f"{i['centroid']}" for i in entry["instances"]]  # fmt: skip
    lines += ["", "Timings: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items())]
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nSummary: {out / 'summary.md'}")
    return summary


def entrypoint() -> None:
    run_cli(run_demo, DemoConfig)


if __name__ == "__main__":
    entrypoint()
