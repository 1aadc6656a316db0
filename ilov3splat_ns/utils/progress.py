"""The training progress log `RUN/progress.jsonl`: one JSON line per logged step of `ns-train ilov3splat`.

    {"step": 41, "end_step": 600, "loss": 0.0831, "iter_s": 0.43, "elapsed_s": 18.2, "remaining_s": 240.4}

`step` is 0-based, `end_step` the step training stops before (resumed runs start above 0), `iter_s` nerfstudio's
running average of the iteration time, `remaining_s` = (end_step - step - 1) × iter_s. A line is written for
every step at which nerfstudio logs the training loss (`--logging.steps-per-log`, 10 by default; the demo passes 1),
appended and flushed as it happens, so another process can follow it: the demo does (`follow_progress`).

nerfstudio's own terminal table shows neither the loss nor correct times for a resumed run, and its tensorboard
events reach the disk in 8 KiB chunks or every 2 minutes; this file is what a live progress line can read.

`track` and `status` are the rich progress bar / spinner of the long steps of our console scripts (clustering, the
eval-view renders); they draw on a terminal only, so logs and tests see none of it.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any, ContextManager, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, TypeVar

PROGRESS_FILE = "progress.jsonl"
"""Name of the progress log in the run folder (beside config.yml)."""

_LOSS_EVENT = "Train Loss"
_ITER_TIME_EVENT = "Train Iter (time)"


def progress_callbacks(trainer) -> List[Any]:
    """The training callbacks that write `trainer.base_dir/progress.jsonl` (empty when there is no trainer).

    Registers a nerfstudio event writer that collects each step's loss and iteration time, and a callback that
    writes the collected line when the next step begins (nerfstudio writes a step's events at its very end) or
    when training ends.
    """
    if trainer is None:
        return []
    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
    from nerfstudio.utils import writer as ns_writer

    start = int(getattr(trainer, "_start_step", 0))
    log = ProgressLog(Path(trainer.base_dir) / PROGRESS_FILE, start, start + int(trainer.config.max_num_iterations))
    ns_writer.EVENT_WRITERS.append(log)

    def flush(step: int) -> None:
        log.flush()

    return [
        TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], flush),
        TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN], flush),
    ]


class ProgressLog:
    """A nerfstudio event writer appending progress lines (see the module docstring).

    Args:
        path: the progress file (truncated when a run starts from step 0, appended to when it resumes).
        start_step: the first step of this `ns-train` process.
        end_step: the step it stops before.
    """

    def __init__(self, path: Path, start_step: int, end_step: int) -> None:
        self.path = Path(path)
        self.start_step = start_step
        self.end_step = end_step
        self._started = time.perf_counter()
        self._pending: Dict[str, float] = {}
        self._pending_step: Optional[int] = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a" if start_step > 0 else "w", encoding="utf8")  # noqa: SIM115 (a live log)

    # nerfstudio's Writer interface (duck-typed: write_out_storage calls these by name)
    def write_scalar(self, name: str, scalar, step: int) -> None:
        if name not in (_LOSS_EVENT, _ITER_TIME_EVENT):
            return
        if self._pending_step is not None and step != self._pending_step:
            self.flush()
        self._pending_step = step
        self._pending[name] = float(scalar)

    def write_scalar_dict(self, name: str, scalar_dict: Dict[str, Any], step: int) -> None:
        pass

    def write_image(self, name: str, image, step: int) -> None:
        pass

    def write_config(self, name: str, config_dict, step: int) -> None:
        pass

    def flush(self) -> None:
        """Write the collected step's line (if it has a loss)."""
        step, values = self._pending_step, self._pending
        self._pending_step, self._pending = None, {}
        if step is None or _LOSS_EVENT not in values or self._file.closed:
            return
        iter_s = values.get(_ITER_TIME_EVENT)
        elapsed = time.perf_counter() - self._started
        if iter_s is None:
            iter_s = elapsed / max(1, step + 1 - self.start_step)
        record = {
            "step": step,
            "end_step": self.end_step,
            "loss": values[_LOSS_EVENT],
            "iter_s": round(iter_s, 4),
            "elapsed_s": round(elapsed, 2),
            "remaining_s": round(max(0, self.end_step - step - 1) * iter_s, 1),
        }
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()


def read_new_records(path: Path, offset: int) -> Tuple[List[Dict[str, Any]], int]:
    """Complete lines of a progress log from byte `offset` on; returns the records and the new offset."""
    try:
        with open(path, "rb") as file:
            file.seek(offset)
            data = file.read()
    except FileNotFoundError:
        return [], offset
    end = data.rfind(b"\n") + 1  # a line being written is read next time
    records = []
    for line in data[:end].splitlines():
        try:
            records.append(json.loads(line))
        except ValueError:
            continue
    return records, offset + end


def follow_progress(path: Path, process: subprocess.Popen, interval_s: float = 0.5) -> Iterator[Dict[str, Any]]:
    """Yield progress records as they are appended to `path` while `process` (the writer) runs, then the rest.
    Between reads it waits up to `interval_s` for the process to end."""
    offset = 0
    while True:
        try:
            process.wait(timeout=interval_s)
            finished = True
        except subprocess.TimeoutExpired:
            finished = False
        records, offset = read_new_records(path, offset)
        yield from records
        if finished:
            return


def format_progress(record: Dict[str, Any]) -> str:
    """One progress line: "step 42/600  loss 0.0831  0.43 s/step  elapsed 0:18  remaining 4:00"."""
    return (
        f"step {record['step'] + 1}/{record['end_step']}  loss {record['loss']:.4f}  {record['iter_s']:.2f} s/step  "
        f"elapsed {_clock(record['elapsed_s'])}  remaining {_clock(record['remaining_s'])}"
    )


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


T = TypeVar("T")


def _console():
    from rich.console import Console

    return Console(stderr=True)


def track(items: Sequence[T], description: str) -> Iterable[T]:
    """`items` with a rich progress bar (count, elapsed, remaining) on a terminal; plain iteration otherwise."""
    from rich.progress import track as rich_track

    console = _console()
    if not console.is_terminal:
        return items
    return rich_track(items, description=description, console=console, transient=True)


def status(message: str) -> ContextManager:
    """A rich spinner with `message` on a terminal while the block runs; nothing otherwise."""
    import contextlib

    console = _console()
    return console.status(message) if console.is_terminal else contextlib.nullcontext()
