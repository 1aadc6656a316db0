"""Jobs through submitit: SLURM on a cluster, the same submission code as local processes elsewhere.

`SlurmConfig` is the one set of `--slurm.*` flags (`ilov3splat-preprocess --executor submitit` and
`ilov3splat-benchmark --executor submitit`); `make_executor` turns it into a `submitit.AutoExecutor`.
`submit_after` submits a job that starts once other jobs succeeded: on SLURM through `--dependency=afterok:...`
(and `--kill-on-invalid-dep=yes`, so a failed dependency cancels it instead of leaving it pending); submitit's
local and debug executors have no dependencies, so there it waits for the jobs' results first and submits only
if they all succeeded. `job_failure` is the one line that names a failed or cancelled job, its error and its log.
submitit is imported only here and only when a job is submitted (pip install submitit).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, List, Literal, Optional, Sequence

from ilov3splat_ns.errors import Ilov3SplatError


class JobError(Ilov3SplatError):
    """submitit is missing, a job could not be submitted, or jobs failed (the message names them)."""


@dataclass
class SlurmConfig:
    """Where and with what resources the jobs run (--executor submitit)."""

    cluster: Literal["auto", "slurm", "local", "debug"] = "auto"
    """submitit executor: auto (SLURM if sbatch is on PATH, else local), slurm, local processes, debug (in-process)."""
    partition: Optional[str] = None
    """SLURM partition (None: the cluster's default)."""
    gpus_per_node: int = 1
    """GPUs per job."""
    cpus_per_task: int = 8
    """CPU cores per job."""
    mem_gb: int = 64
    """Memory per job, GiB."""
    timeout_min: int = 720
    """Wall-clock limit per job, minutes."""
    array_parallelism: int = 64
    """At most this many jobs of an array run at once."""
    folder: Optional[Path] = None
    """submitit's folder of pickled jobs, results and per-job logs, on a shared file system (default: printed)."""

    def validate(self) -> None:
        """Range checks; raise JobError naming the flag."""
        for name in ("gpus_per_node", "cpus_per_task", "mem_gb", "timeout_min", "array_parallelism"):
            minimum = 0 if name == "gpus_per_node" else 1
            if getattr(self, name) < minimum:
                flag = "--slurm." + name.replace("_", "-")
                raise JobError(f"{flag} {getattr(self, name)}: must be at least {minimum}")


def _submitit():
    try:
        import submitit
    except ImportError:
        raise JobError("--executor submitit: submitit is not installed; pip install 'submitit>=1.5'") from None
    return submitit


def make_executor(config: SlurmConfig, folder: Path, name: str, gpus_per_node: Optional[int] = None):
    """A `submitit.AutoExecutor` writing into `config.folder or folder`, with `config`'s resources.

    Args:
        name: the job name (SLURM's --job-name).
        gpus_per_node: instead of `config.gpus_per_node` (e.g. 0 for a step that runs no model).
    """
    submitit = _submitit()
    config.validate()
    cluster = None if config.cluster == "auto" else config.cluster
    executor = submitit.AutoExecutor(folder=str(Path(config.folder or folder)), cluster=cluster)
    gpus = config.gpus_per_node if gpus_per_node is None else gpus_per_node
    parameters: dict = dict(name=name, timeout_min=config.timeout_min, cpus_per_task=config.cpus_per_task,
                            mem_gb=config.mem_gb, slurm_array_parallelism=config.array_parallelism)  # fmt: skip
    if gpus > 0:  # none asked: no --gpus-per-node line (some SLURM versions refuse a count of 0)
        parameters["gpus_per_node"] = gpus
    if config.partition:
        parameters["slurm_partition"] = config.partition
    executor.update_parameters(**parameters)
    return executor


def on_slurm(executor) -> bool:
    """Whether `executor` submits to SLURM (which has job dependencies)."""
    return getattr(executor, "cluster", None) == "slurm"


def submit_after(executor, after: Sequence[Any], names: Sequence[str], function: Callable, *args: Any):
    """Submit `function(*args)` to run once every job of `after` has succeeded.

    On SLURM the job is queued now with `afterok` on them. submitit's local and debug executors have no
    dependencies: this waits for `after`'s results and submits only when all succeeded.

    Args:
        names: one name per job of `after`, for the failure line.

    Raises:
        JobError: (local / debug) a job of `after` failed: one line naming each failed job and its log.
    """
    if on_slurm(executor) and after:
        # an array's tasks are "<array>_<i>": afterok on the array id waits for all of them
        ids = ":".join(dict.fromkeys(str(job.job_id).split("_")[0] for job in after))
        executor.update_parameters(slurm_additional_parameters={"dependency": f"afterok:{ids}",
                                                                "kill-on-invalid-dep": "yes"})  # fmt: skip
        try:
            return executor.submit(function, *args)
        finally:
            executor.update_parameters(slurm_additional_parameters={})
    failures = failed_jobs(after, names)
    if failures:
        raise JobError("; ".join(failures))
    return executor.submit(function, *args)


def failed_jobs(jobs: Sequence[Any], names: Sequence[str]) -> List[str]:
    """Wait for `jobs`; one line (`job_failure`) for each that failed or was cancelled, in order."""
    return [line for job, name in zip(jobs, names) if (line := job_failure(job, name)) is not None]


def job_failure(job, name: str) -> Optional[str]:
    """Wait for `job`; None when it succeeded, else "NAME (job ID) failed: ERROR; log: PATH" (or "was cancelled /
    ended STATE")."""
    submitit = _submitit()
    try:
        error = job.exception()
    except submitit.core.utils.UncompletedJobError as err:  # never completed (SLURM: cancelled, timed out)
        error = err
    if error is None:
        return None
    if not isinstance(error, submitit.core.utils.FailedJobError):  # no result was written: cancelled or killed
        return f"{name} (job {job.job_id}) ended {job.state} without a result; log: {job.paths.stderr}"
    # submitit's message: a header, the job's traceback between two dashed lines, then where the logs are
    parts = str(error).split(_TRACE_RULE)
    trace = parts[1] if len(parts) >= 3 else str(error)
    return f"{name} (job {job.job_id}) failed: {last_error_line(trace)}; log: {job.paths.stderr}"


_TRACE_RULE = "----------------------\n"


def last_error_line(trace: str) -> str:
    """The exception line of a traceback text, without the exception class's module ("pkg.mod.Error: text" ->
    "text"; a class that is no user-facing error keeps its name)."""
    lines = [line.strip() for line in trace.strip().splitlines() if line.strip() and not line.startswith(" ")]
    last = lines[-1] if lines else trace.strip()
    head, sep, text = last.partition(": ")
    if sep and head.replace(".", "").replace("_", "").isalnum() and head.endswith("Error"):
        return text if "ilov3splat_ns" in head else f"{head.rsplit('.', 1)[-1]}: {text}"
    return last


def cancel_local(jobs: Sequence[Any]) -> None:
    """Cancel the unfinished jobs of a local executor (a stopped command leaves no local job behind; SLURM jobs
    are left to run, and the next run resumes from what they wrote)."""
    for job in jobs:
        if type(job).__name__ in ("LocalJob", "DebugJob") and not job.done():
            job.cancel(check=False)
