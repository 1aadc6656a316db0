"""`ilov3splat-benchmark`: reproduce the paper's tables, one suite at a time.

    ilov3splat-benchmark --suite lerf-ovs --data-root DATA      # Table 1: figurines, teatime, ramen, waldo_kitchen
    ilov3splat-benchmark --suite scannet --data-root DATA       # Table 2: OpenGaussian's ten ScanNet scenes
    ilov3splat-benchmark --suite synthetic --data-root DATA     # the synthetic demo (generated when missing)

For each scene of `configs/<suite>/*.yaml` whose folder is under --data-root: build the semantic cache if the
scene has none (ilov3splat-preprocess, or the oracle cache for synthetic scenes), train (`ns-train ilov3splat`),
evaluate (`ns-eval`, which adds the semantic metrics), then write OUTPUT/<suite>/results.md and results.json with
the paper's rows beside ours and the time each stage took. Scenes already done (same config) are not redone;
scenes not present are listed, not fatal; a failed scene is reported with its log and the others go on.

Scenes run on a job engine: `--executor local` (default; `--jobs N` scenes at a time, concurrent.futures) or
`--executor submitit` (SLURM through submitit: each scene's preprocess, train and eval as three jobs, each
starting after the one before succeeded; `--slurm.*` for partition and resources, `--slurm.cluster local` for
local processes; docs/evaluation.md "Running on a SLURM cluster").
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.evaluation.scenes import SceneConfig, load_suite
from ilov3splat_ns.formats.scannet import SCANNET_EXCLUDED_CLASSES
from ilov3splat_ns.utils.checkpoints import CheckpointFileError, check_checkpoint_file
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.io import atomic_write_text
from ilov3splat_ns.utils.jobs import JobError, SlurmConfig
from ilov3splat_ns.utils.processes import children_end_with_this_process, run_child
from ilov3splat_ns.utils.run_lock import RunFolderLock

STAGES = ("preprocess", "train", "eval")
RESULT_FILE = "result.json"
STATUS_FILE = "status.json"
STAGE_TIMES_FILE = "stage_times.json"


class BenchmarkError(Ilov3SplatError):
    """A benchmark run cannot start, or some scenes failed (the message lists them and their logs)."""


@dataclass
class BenchmarkConfig:
    """Preprocess, train and evaluate every scene of a suite present under --data-root; write the paper's tables."""

    suite: Literal["lerf-ovs", "scannet", "synthetic"]
    """Which table: lerf-ovs (Table 1), scannet (Table 2) or synthetic."""
    data_root: Path = Path("data")
    """Folder holding the downloaded data (layout: docs/evaluation.md)."""
    output_dir: Path = Path("outputs/benchmark")
    """Runs, logs and tables go to OUTPUT/<suite>/."""
    configs_dir: Optional[Path] = None
    """Folder of the per-scene configs (<suite>/<scene>.yaml); default: configs/ of the source checkout."""
    scenes: Tuple[str, ...] = ()
    """Only these scenes (default: all of the suite)."""
    iterations: Optional[int] = None
    """Train every scene for this many iterations instead of its config's (quick checks)."""
    jobs: int = 1
    """Scenes run at a time on this machine (local executor, and submitit's --slurm.cluster local)."""
    executor: Literal["local", "submitit"] = "local"
    """Job engine: local processes, or SLURM through submitit (pip install submitit)."""
    slurm: SlurmConfig = field(default_factory=SlurmConfig)
    """Resources of each stage's job and the submitit folder (default OUTPUT/<suite>/submitit; --executor submitit)."""
    rerun: bool = False
    """Redo scenes that already have a result with the same config."""


# ----------------------------------------------------------------------------------------------------------------
# One scene (runs in a worker: a thread of this process, or a SLURM job)


def scene_fingerprint(scene: SceneConfig, iterations: int) -> str:
    """Hash of what a scene's result depends on (its config and the iteration count)."""
    payload = json.dumps({**scene.as_dict(), "iterations": iterations}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _status(folder: Path, stage: str) -> None:
    atomic_write_text(folder / STATUS_FILE, json.dumps({"stage": stage, "time": time.time()}) + "\n")


def _run_logged(command: List[str], log: Path) -> None:
    env = dict(os.environ)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w", encoding="utf8") as f:
        f.write("$ " + shlex.join(command) + "\n")
        f.flush()
        returncode = run_child(command, stdout=f, env=env)  # dies with this process: no orphaned training
    if returncode != 0:
        raise BenchmarkError(f"{shlex.join(command[:4])} ... exited {returncode}; log: {log}")


def _cache_ready(scene: SceneConfig, scene_dir: Path) -> bool:
    """Whether the scene folder holds a whole semantic cache (and a synthetic scene its images): the preprocess
    stage's output."""
    from ilov3splat_ns.formats.cache_layout import CacheError
    from ilov3splat_ns.formats.cache_reader import SemanticCache

    if scene.preprocess == "oracle" and not (scene_dir / "transforms.json").is_file():
        return False
    try:
        SemanticCache.open(scene_dir)
    except CacheError:
        return False
    return True


def _preprocess(scene: SceneConfig, scene_dir: Path, logs: Path) -> None:
    if scene.preprocess == "oracle" and not (scene_dir / "transforms.json").is_file():
        from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene

        generate_scene(SyntheticSceneConfig(**scene.synthetic), scene_dir)
    if _cache_ready(scene, scene_dir):
        return  # already built
    if scene.preprocess == "oracle":
        from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache

        build_oracle_cache(OracleCacheConfig(data=scene_dir))
    else:
        _run_logged([sys.executable, "-m", "ilov3splat_ns.preprocess.cli", "--data", str(scene_dir)],
                    logs / "preprocess.log")  # fmt: skip


def train_command(scene: SceneConfig, scene_dir: Path, runs_dir: Path, iterations: int, labels: Optional[Path]):
    """The `ns-train ilov3splat` (or `ilov3splat-short`) command of a scene."""
    command = [sys.executable, "-m", "nerfstudio.scripts.train", scene.method, "--output-dir", str(runs_dir),
               "--experiment-name", scene.scene, "--timestamp", "run", "--max-num-iterations", str(iterations),
               "--steps-per-save", str(iterations), "--vis", "tensorboard",
               "--pipeline.semantic-eval.clustering.min-cluster-size", str(scene.min_cluster_size),
               "--pipeline.semantic-eval.selection-threshold", str(scene.selection_threshold)]  # fmt: skip
    if labels is not None:
        command += ["--pipeline.semantic-eval.labels", str(labels)]
    if tuple(scene.exclude_classes) != SCANNET_EXCLUDED_CLASSES:
        command += ["--pipeline.semantic-eval.exclude-classes", *scene.exclude_classes]
    command += [*scene.train_args, scene.dataparser, "--data", str(scene_dir)]
    command += [arg.replace("{data}", str(scene_dir)) for arg in scene.dataparser_args]
    return command


def run_scene(scene: SceneConfig, data_root: Path, out_dir: Path, iterations: Optional[int] = None) -> Dict:
    """Preprocess (if needed), train (unless the final checkpoint exists) and evaluate one scene; returns and
    writes OUT/<scene>/result.json."""
    for stage in STAGES:
        result = run_scene_stage(stage, scene, data_root, out_dir, iterations)
    return result


def run_scene_stage(
    stage: str, scene: SceneConfig, data_root: Path, out_dir: Path, iterations: Optional[int] = None
) -> Optional[Dict]:
    """One stage of one scene ("preprocess", "train" or "eval"; with --executor submitit each is a job of its own,
    started after the one before). A finished stage is not redone (the cache exists, the final checkpoint is whole);
    eval writes and returns OUT/<scene>/result.json, the others None. Each stage's seconds and wall-clock window go
    to OUT/<scene>/stage_times.json, which the eval stage reads into the result."""
    iterations = iterations or scene.iterations
    folder = out_dir / scene.scene
    logs = folder / "logs"
    scene_dir = (data_root / scene.data).resolve()
    labels = (data_root / scene.labels).resolve() if scene.labels else None
    run_dir = _run_dir(scene, out_dir)
    eval_json = folder / "eval.json"

    _status(folder, stage)
    window = [time.time()]
    start = time.perf_counter()
    if stage == "preprocess":
        _preprocess(scene, scene_dir, logs)
    elif stage == "train":
        if not _finished(_final_checkpoint(scene, out_dir, iterations)):
            _run_logged(train_command(scene, scene_dir, folder / "runs", iterations, labels), logs / "train.log")
    elif stage == "eval":
        _run_logged([sys.executable, "-m", "nerfstudio.scripts.eval", "--load-config", str(run_dir / "config.yml"),
                     "--output-path", str(eval_json)], logs / "eval.log")  # fmt: skip
    else:
        raise BenchmarkError(f"stage {stage!r}: not one of {', '.join(STAGES)}")
    times = _stage_times(folder)
    times[stage] = {"seconds": round(time.perf_counter() - start, 2), "window": [*window, time.time()]}
    atomic_write_text(folder / STAGE_TIMES_FILE, json.dumps(times, indent=2) + "\n")
    if stage != "eval":
        return None

    metrics = json.loads(eval_json.read_text(encoding="utf8"))["results"]
    keys = ("psnr", "ssim", "psnr_min", "psnr_min_view", "per_view", "selection_miou", "selection_macc",
            "selection_pairs", "selection_per_view", "selection_worst_view", "selection_worst_view_miou",
            "selection_min_iou", "selection_count_right", "selection_counts", "instance_miou", "instance_macc",
            "instance_count", "instance_min_iou", "instance_predicted", "instance_precision_25",
            "instance_precision_50")  # fmt: skip
    result = {"scene": scene.scene, "suite": scene.suite, "status": "done", "config": str(run_dir / "config.yml"),
              "fingerprint": scene_fingerprint(scene, iterations), "iterations": iterations,
              **{k: metrics[k] for k in keys if k in metrics}, "eval_json": str(eval_json),
              "timings_s": {k: times[k]["seconds"] for k in STAGES if k in times},
              "train_window": times.get("train", {}).get("window")}  # fmt: skip
    atomic_write_text(folder / RESULT_FILE, json.dumps(result, indent=2) + "\n")
    _status(folder, "done")
    return result


def _stage_times(folder: Path) -> Dict[str, Dict]:
    try:
        return json.loads((folder / STAGE_TIMES_FILE).read_text(encoding="utf8"))
    except (OSError, json.JSONDecodeError):
        return {}


def _run_dir(scene: SceneConfig, out_dir: Path) -> Path:
    return out_dir / scene.scene / "runs" / scene.scene / scene.method / "run"


def _final_checkpoint(scene: SceneConfig, out_dir: Path, iterations: int) -> Path:
    return _run_dir(scene, out_dir) / "nerfstudio_models" / f"step-{iterations - 1:09d}.ckpt"


def _stage_done(stage: str, scene: SceneConfig, data_root: Path, out_dir: Path, iterations: int) -> bool:
    """Whether a stage's output is there already (preprocess: the images and a whole cache; train: the whole final
    checkpoint), so that --executor submitit submits no job for it. Eval is done only with the scene's result,
    which is kept before any stage runs."""
    if stage == "preprocess":
        return _cache_ready(scene, (data_root / scene.data).resolve())
    if stage == "train":
        return _finished(_final_checkpoint(scene, out_dir, iterations))
    return False


def _finished(checkpoint: Path) -> bool:
    """Whether the final checkpoint is there and whole (a training killed while saving it is redone)."""
    if not checkpoint.is_file():
        return False
    try:
        check_checkpoint_file(checkpoint)
    except CheckpointFileError:
        return False
    return True


def _default_semantic_start_step(scene: SceneConfig) -> int:
    """The semantic start step of the scene's ns-train method as registered (`ilov3splat`, `ilov3splat-short`, ...):
    read from nerfstudio's method registry, the same configs ns-train builds."""
    from nerfstudio.plugins.registry import discover_methods

    methods, _ = discover_methods()
    if scene.method not in methods:
        raise BenchmarkError(f"{scene.path or scene.key}: method {scene.method!r} is not a registered ns-train method "
                             f"({', '.join(sorted(m for m in methods if 'ilov3splat' in m))}); fix the scene's "
                             f"'method'")  # fmt: skip
    return int(methods[scene.method].pipeline.model.semantic_start_step)


def check_scene_schedule(scene: SceneConfig, iterations: int) -> None:
    """Refuse, before anything runs, an iteration count that ends before the scene's semantic start step (its
    mIoU would be 0): the same check as the demo's."""
    start = scene.semantic_start_step()
    if start is None:
        start = _default_semantic_start_step(scene)
    where = "--iterations" if iterations != scene.iterations else f"{scene.path or scene.key}: iterations"
    from ilov3splat_ns.losses import check_semantic_schedule  # here: the job processes import no torch

    check_semantic_schedule(iterations, start, iterations_flag=where,
                            start_flag=f"{scene.key}: --pipeline.model.semantic-start-step")  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# The suite


def _scene_present(scene: SceneConfig, data_root: Path) -> bool:
    return scene.preprocess == "oracle" or (data_root / scene.data).is_dir()


def _previous_result(folder: Path, fingerprint: str) -> Optional[Dict]:
    try:
        result = json.loads((folder / RESULT_FILE).read_text(encoding="utf8"))
    except (OSError, json.JSONDecodeError):
        return None
    return result if result.get("fingerprint") == fingerprint and result.get("status") == "done" else None


def _scene_jobs(config: BenchmarkConfig, scene: SceneConfig, data_root: Path, out_dir: Path) -> Dict:
    """--executor submitit: the scene's preprocess, train and eval jobs, each after the one before (SLURM: all three
    queued at once with `afterok`; submitit's local executor has no dependencies, so there each is submitted once
    the one before succeeded); waits for the eval job's result.

    Raises:
        JobError: one line naming the scene's first failed or cancelled job, its error and its log.
    """
    from ilov3splat_ns.utils.jobs import failed_jobs, job_failure, make_executor, submit_after

    executor = make_executor(config.slurm, _jobs_folder(config, out_dir), f"benchmark-{scene.scene}")
    iterations = config.iterations or scene.iterations
    jobs, names = [], []
    for stage in STAGES:
        if not jobs and _stage_done(stage, scene, data_root, out_dir, iterations):
            # a rerun: a job (queued on SLURM) only to find the output there is not submitted
            print(f"{scene.scene}: {stage} done before, no job")
            continue
        try:
            job = submit_after(executor, jobs[-1:], names[-1:], run_scene_stage, stage, scene, data_root, out_dir,
                               config.iterations)  # fmt: skip
        except JobError as err:
            raise JobError(f"{err}; rerun the same command to resume") from None
        jobs.append(job)
        names.append(f"{stage} job")
        print(f"{scene.scene}: {stage} job {job.job_id} (log: {job.paths.stdout})")
    failure = job_failure(jobs[-1], names[-1])
    if failure is not None:
        raise JobError("; ".join(failed_jobs(jobs, names)[:1] or [failure]) + "; rerun the same command to resume")
    return jobs[-1].result()


def _jobs_folder(config: BenchmarkConfig, out_dir: Path) -> Path:
    return Path(config.slurm.folder).resolve() if config.slurm.folder else out_dir / "submitit"


def _executor(config: BenchmarkConfig, out_dir: Path, todo: List[SceneConfig]):
    """Runs one function per scene: `run_scene` in a worker thread (local), or `_scene_jobs` (submitit: its thread
    only submits and waits; every scene at once on SLURM, --jobs scenes at a time on local processes)."""
    if config.executor == "local":
        # Each scene's heavy steps are subprocesses (ns-train, ns-eval); a thread per scene waits on them.
        return ThreadPoolExecutor(max_workers=max(1, config.jobs)), run_scene
    from ilov3splat_ns.utils.jobs import make_executor, on_slurm

    slurm = on_slurm(make_executor(config.slurm, _jobs_folder(config, out_dir), "benchmark"))
    print(f"submitit folder and per-job logs: {_jobs_folder(config, out_dir)}")

    def scene_jobs(scene: SceneConfig, data_root: Path, out_dir: Path, iterations: Optional[int]) -> Dict:
        return _scene_jobs(config, scene, data_root, out_dir)

    return ThreadPoolExecutor(max_workers=max(1, len(todo) if slurm else config.jobs)), scene_jobs


def run_benchmark(config: BenchmarkConfig) -> Dict:
    """`ilov3splat-benchmark`; returns the suite's JSON table."""
    if config.jobs < 1:
        raise BenchmarkError(f"--jobs {config.jobs}: must be >= 1")
    if config.iterations is not None and config.iterations < 1:
        raise BenchmarkError(f"--iterations {config.iterations}: must be >= 1")
    scenes = load_suite(config.suite, config.configs_dir)
    if config.scenes:
        unknown = sorted(set(config.scenes) - {s.scene for s in scenes})
        if unknown:
            raise BenchmarkError(f"--scenes {unknown[0]}: no such {config.suite} scene; known: "
                                 f"{', '.join(s.scene for s in scenes)}")  # fmt: skip
        scenes = [s for s in scenes if s.scene in config.scenes]
    for scene in scenes:
        check_scene_schedule(scene, config.iterations or scene.iterations)
    data_root = config.data_root.resolve()
    out_dir = (config.output_dir / config.suite).resolve()
    results: Dict[str, Dict] = {}
    todo: List[SceneConfig] = []
    for scene in scenes:
        if not _scene_present(scene, data_root):
            results[scene.scene] = {"scene": scene.scene, "status": "missing", "data": str(data_root / scene.data)}
            continue
        previous = None if config.rerun else _previous_result(out_dir / scene.scene,
                                                              scene_fingerprint(scene, config.iterations or
                                                                                scene.iterations))  # fmt: skip
        if previous is not None:
            results[scene.scene] = {**previous, "resumed": True}
        else:
            todo.append(scene)
    missing = [s for s, r in results.items() if r["status"] == "missing"]
    if missing:
        print(f"missing under {data_root} (skipped): " + ", ".join(f"{s} ({results[s]['data']})" for s in missing))
    with contextlib.ExitStack() as held, children_end_with_this_process():
        for scene in todo:  # one benchmark per scene folder: a second one (or a rerun beside a live one) stops here
            held.enter_context(RunFolderLock(out_dir / scene.scene, "ilov3splat-benchmark"))
        return _run_scenes(config, scenes, todo, results, data_root, out_dir)


def _run_scenes(config: BenchmarkConfig, scenes: List[SceneConfig], todo: List[SceneConfig], results: Dict[str, Dict],
                data_root: Path, out_dir: Path) -> Dict:  # fmt: skip
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from ilov3splat_ns.evaluation.tables import suite_tables

    failures: List[str] = []
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} stages"),
               TimeElapsedColumn())  # fmt: skip
    with Progress(*columns) as progress:
        tasks = {}
        for scene in scenes:
            if scene.scene in results:
                done = results[scene.scene]["status"] != "missing"
                progress.add_task(f"{scene.scene}: {'done (resumed)' if done else 'missing'}", total=len(STAGES),
                                  completed=len(STAGES) if done else 0)  # fmt: skip
        for scene in todo:
            tasks[scene.scene] = progress.add_task(f"{scene.scene}: queued", total=len(STAGES))
        executor, run = _executor(config, out_dir, todo)
        futures = {scene.scene: executor.submit(run, scene, data_root, out_dir, config.iterations)
                   for scene in todo}  # fmt: skip
        pending = dict(futures)
        while pending:
            for name, future in list(pending.items()):
                stage = _read_stage(out_dir / name)
                if future.done():
                    del pending[name]
                    try:
                        results[name] = future.result()
                        progress.update(tasks[name], description=f"{name}: done", completed=len(STAGES))
                    except Exception as err:  # a failed scene is reported; the others go on
                        results[name] = {"scene": name, "status": "failed", "error": str(err)}
                        failures.append(f"{name}: {err}")
                        progress.update(tasks[name], description=f"{name}: FAILED at {stage}")
                elif stage in STAGES:
                    progress.update(tasks[name], description=f"{name}: {stage}", completed=STAGES.index(stage))
            if pending:
                _wait_any(list(pending.values()), timeout=0.5)
        if hasattr(executor, "shutdown"):
            executor.shutdown()
    markdown, table = suite_tables(config.suite, results, [s.scene for s in scenes])
    atomic_write_text(out_dir / "results.md", markdown)
    atomic_write_text(out_dir / "results.json", json.dumps(table, indent=2) + "\n")
    print(markdown)
    print(f"Tables: {out_dir / 'results.md'}, {out_dir / 'results.json'}")
    if failures:
        raise BenchmarkError(f"{len(failures)} scene(s) failed: " + "; ".join(failures))
    return table


def _read_stage(folder: Path) -> Optional[str]:
    try:
        return json.loads((folder / STATUS_FILE).read_text(encoding="utf8"))["stage"]
    except (OSError, json.JSONDecodeError, KeyError):
        return None


def _wait_any(futures, timeout: float) -> None:
    """Block until one future finishes or `timeout` passes (a thread per scene: its result is the scene's)."""
    import concurrent.futures

    concurrent.futures.wait(futures, timeout=timeout, return_when=concurrent.futures.FIRST_COMPLETED)


def entrypoint() -> None:
    run_cli(run_benchmark, BenchmarkConfig)


if __name__ == "__main__":
    entrypoint()
