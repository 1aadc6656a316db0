"""--executor submitit through submitit's local executor (no SLURM here): the same submission code a cluster runs,
with each job a separate process.

Checked: `ilov3splat-preprocess --executor submitit --shards 2` (an array of two shard jobs, then the finalize job)
writes bitwise the cache of one sequential run; a shard that fails (a corrupt view) is named in one line with its
log, the exit status is 2, the other shard's views are kept and the rerun computes only what is missing; the
`--slurm.*` flags parse into the shared `SlurmConfig`; the failure line of a job's traceback. The benchmark's
jobs (preprocess, train, eval of a scene, a failed training, resume): tests/test_benchmark.py, after the same suite
with the local executor.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from cache_snapshots import STAGES, cache_files
from tiny_models import tiny_config

from ilov3splat_ns.preprocess.cli import PreprocessConfig, preprocess_scene
from ilov3splat_ns.preprocess.models import PreprocessError
from ilov3splat_ns.utils.cli import one_line_errors
from ilov3splat_ns.utils.jobs import JobError, SlurmConfig, last_error_line

pytest.importorskip("submitit")

TESTS = Path(__file__).resolve().parent
NUM_VIEWS = 6


@pytest.fixture(autouse=True)
def jobs_find_tiny_models(monkeypatch):
    """A job process unpickles its initializer `tiny_models.register` by name: tests/ on its path."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p))


@pytest.fixture(scope="module")
def base_scene(tmp_path_factory) -> Path:
    from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene

    out = tmp_path_factory.mktemp("jobs") / "scene"
    generate_scene(SyntheticSceneConfig(num_views=NUM_VIEWS, width=64, height=48), out)
    return out


@pytest.fixture(scope="module")
def reference(base_scene, tmp_path_factory) -> Path:
    """The scene preprocessed by one process."""
    scene = Path(shutil.copytree(base_scene, tmp_path_factory.mktemp("one") / "scene"))
    preprocess_scene(tiny_config(scene))
    return scene


def local_jobs(folder: Path) -> SlurmConfig:
    return SlurmConfig(cluster="local", gpus_per_node=0, cpus_per_task=1, mem_gb=1, timeout_min=30, folder=folder)


@pytest.mark.slow
def test_failed_shard_is_named_then_the_rerun_equals_one_run(base_scene, reference, tmp_path, capsys):
    """An array of two shard jobs, one failing on a corrupt view: named in one line with its log, exit status 2, the
    other views kept, no finalize; with the view fixed the rerun computes only it and the finalize job writes the
    cache of one sequential run; a third run resubmits and the shards find every view on disk. (One test: each
    submitit round starts three job processes.)"""
    from tiny_models import register

    scene = Path(shutil.copytree(base_scene, tmp_path / "scene"))
    good = (scene / "images" / "frame_00004.png").read_bytes()
    (scene / "images" / "frame_00004.png").write_bytes(b"not a png")  # view 4: shard 0/2's third view
    config = tiny_config(scene, executor="submitit", shards=2, slurm=local_jobs(tmp_path / "submitit"))
    with pytest.raises(SystemExit) as exit_info, one_line_errors():
        preprocess_scene(config, shard_initializer=register)
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    error = lines[-1]
    assert error.startswith("error: --executor submitit --shards 2: shard 0/2 (job ")
    assert "frame_00004.png: cannot read image" in error and "shard 1/2" not in error
    assert f"log: {tmp_path / 'submitit'}" in error and error.endswith("rerun the same command to resume")
    assert not (scene / "ilov3splat_cache" / "manifest.json").exists()  # no finalize after a failed shard
    masks = sorted(p.stem for p in (scene / "ilov3splat_cache" / "masks").glob("*.npy"))
    assert masks == ["frame_00000", "frame_00001", "frame_00002", "frame_00003", "frame_00005"]
    # every job wrote its log into the submitit folder: here the two shards of the array, no finalize job
    assert len(list((tmp_path / "submitit").glob("*_log.err"))) == 2
    # fixed image: the rerun computes view 4 only and the cache equals the one-process cache
    (scene / "images" / "frame_00004.png").write_bytes(good)
    report = preprocess_scene(config, shard_initializer=register)
    assert report.computed == {s: 1 for s in STAGES} and report.reused == {s: NUM_VIEWS - 1 for s in STAGES}
    assert report.cache is not None and report.cache.stems == [f"frame_{i:05d}" for i in range(NUM_VIEWS)]
    assert cache_files(scene) == cache_files(reference)
    assert len(list((tmp_path / "submitit").glob("*_log.err"))) == 2 + 3  # two shards and the finalize job
    # a rerun resubmits, and the shards find every view on disk
    again = preprocess_scene(config, shard_initializer=register)
    assert again.computed == {s: 0 for s in STAGES} and again.reused == {s: NUM_VIEWS for s in STAGES}
    assert again.models_loaded == []
    assert cache_files(scene) == cache_files(reference)


def test_flags_and_their_checks(tmp_path):
    import tyro

    args = ["--data", str(tmp_path), "--executor", "submitit", "--shards", "8", "--slurm.cluster", "local",
            "--slurm.partition", "gpu", "--slurm.gpus-per-node", "1", "--slurm.timeout-min", "90",
            "--slurm.array-parallelism", "4", "--slurm.folder", str(tmp_path / "jobs")]  # fmt: skip
    config = tyro.cli(PreprocessConfig, args=args)
    assert (config.executor, config.shards) == ("submitit", 8)
    assert config.slurm == SlurmConfig(cluster="local", partition="gpu", gpus_per_node=1, timeout_min=90,
                                       array_parallelism=4, folder=tmp_path / "jobs")  # fmt: skip
    cases = [
        (dict(shards=2), r"--shards 2: is for --executor submitit; use --jobs"),
        (dict(executor="submitit", jobs=2), r"--jobs 2: is for --executor local"),
        (dict(executor="submitit", shard="0/2"), r"--shard '0/2': --executor submitit submits"),
        (dict(executor="submitit", shards=0), r"--shards 0: must be at least 1"),
    ]
    for overrides, message in cases:
        with pytest.raises(PreprocessError, match=message):
            tiny_config(tmp_path, **overrides).validate()
    with pytest.raises(JobError, match=r"--slurm.timeout-min 0: must be at least 1"):
        tiny_config(tmp_path, executor="submitit", slurm=SlurmConfig(timeout_min=0)).validate()


def test_last_error_line_of_a_job_trace():
    trace = ("Job (task=0) failed during processing with trace:\n----------------------\nTraceback (most recent "
             "call last):\n  File \"x.py\", line 1, in <module>\n    f()\n"
             "ilov3splat_ns.preprocess.models.PreprocessError: a.png: cannot read image\n")  # fmt: skip
    assert last_error_line(trace) == "a.png: cannot read image"
    assert last_error_line("Traceback:\n  x\nRuntimeError: CUDA out of memory") == "RuntimeError: CUDA out of memory"


def test_slurm_scripts_of_an_array_and_its_dependent_job(tmp_path):
    """What reaches sbatch on a cluster (submitit's own mock of sbatch/sacct, no SLURM here): the --slurm.* resources
    in both scripts, the array's size and parallelism, and the dependent job's afterok on the array id."""
    from submitit.core.test_core import MockedSubprocess

    from ilov3splat_ns.utils.jobs import make_executor, on_slurm, submit_after

    config = SlurmConfig(cluster="slurm", partition="gpu", gpus_per_node=2, cpus_per_task=4, mem_gb=16,
                         timeout_min=90, array_parallelism=3, folder=tmp_path)  # fmt: skip
    with MockedSubprocess(known_cmds=["srun"]).context():
        executor = make_executor(config, tmp_path / "unused", "preprocess-kitchen")
        assert on_slurm(executor)
        shards = executor.map_array(print, [0, 1, 2, 3])
        finalizer = make_executor(config, tmp_path / "unused", "preprocess-kitchen-finalize", gpus_per_node=0)
        final = submit_after(finalizer, shards, ["shard 0/4", "shard 1/4", "shard 2/4", "shard 3/4"], print, "x")
    array_id = shards[0].job_id.split("_")[0]
    assert [job.job_id for job in shards] == [f"{array_id}_{i}" for i in range(4)] and final.job_id != array_id
    array = shards[0].paths.submission_file.read_text().splitlines()
    for line in ("--array=0-3%3", "--partition=gpu", "--gpus-per-node=2", "--cpus-per-task=4", "--mem=16GB",
                 "--time=90", "--job-name=preprocess-kitchen", f"--error={tmp_path}/%A_%a_0_log.err"):  # fmt: skip
        assert f"#SBATCH {line}" in array
    assert not any("dependency" in line for line in array)
    script = final.paths.submission_file.read_text().splitlines()
    assert f"#SBATCH --dependency=afterok:{array_id}" in script and "#SBATCH --kill-on-invalid-dep=yes" in script
    assert "#SBATCH --partition=gpu" in script and not any("gpus" in line for line in script)  # finalize: no GPU


@pytest.mark.slow
def test_a_job_killed_before_its_result_is_named_by_its_state(tmp_path, monkeypatch):
    """A job that ended without writing a result (scancel, a time limit or the OOM killer on SLURM; here a local job
    that aborts) is one line: its name, id, state and log, not a traceback."""
    from submitit.core.core import Job

    from ilov3splat_ns.utils.jobs import job_failure, make_executor

    # submitit waits 15 s for the result file of an ended job (a shared filesystem may show it late); here the
    # folder is local and the job wrote none: 1 s
    monkeypatch.setattr(Job, "_results_timeout_s", 1)

    executor = make_executor(local_jobs(tmp_path), tmp_path, "killed")
    job = executor.submit(os.abort)  # SIGABRT: the job process dies before submitit writes a result
    line = job_failure(job, "shard 0/2")
    assert line == f"shard 0/2 (job {job.job_id}) ended {job.state} without a result; log: {job.paths.stderr}"
    assert job_failure(executor.submit(int, "3"), "ok") is None
