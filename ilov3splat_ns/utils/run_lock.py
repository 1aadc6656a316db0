"""One writer per run folder: an advisory lock its writer holds for as long as it lives.

`ns-train ilov3splat` (through the pipeline's training set-up) and `ilov3splat-benchmark` (per scene folder) take
`FOLDER/.ilov3splat.lock` with `flock`; a second writer on the same folder stops with one line naming the first
one's process. The kernel drops the lock when its holder exits, however it dies (kill -9 included), so a lock is
never stale: the next run after a crash starts as usual. The file stays (its contents: the holder's pid and command).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Dict, Optional, Union

from ilov3splat_ns.errors import Ilov3SplatError

LOCK_FILE = ".ilov3splat.lock"
"""The lock file in a run (or benchmark scene) folder."""

_HELD: Dict[str, "RunFolderLock"] = {}


class RunFolderBusyError(Ilov3SplatError):
    """Another process is writing the folder."""


class RunFolderLock:
    """The write lock of one folder (released on `release()` or when the process exits).

    Args:
        folder: the run folder (created when missing).
        holder: what holds it, for the message a second writer gets (e.g. "ns-train", "ilov3splat-benchmark").
    """

    def __init__(self, folder: Union[str, Path], holder: str) -> None:
        self.folder = Path(folder)
        self.holder = holder
        self._fd: Optional[int] = None

    def acquire(self) -> "RunFolderLock":
        """Take the lock or raise RunFolderBusyError naming the process that holds it."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / LOCK_FILE
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            _lock_exclusive(fd)
        except BlockingIOError:
            os.close(fd)
            other = _read_holder(path)
            raise RunFolderBusyError(f"{self.folder}: another process is writing this run folder ({other}); wait "
                                     f"for it to finish or stop it, then run again") from None  # fmt: skip
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps({"pid": os.getpid(), "holder": self.holder, "argv": sys.argv}) + "\n").encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> "RunFolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def hold_run_folder(folder: Union[str, Path], holder: str) -> RunFolderLock:
    """Lock `folder` for the rest of this process (once per folder; a second call returns the held lock)."""
    key = str(Path(folder).resolve())
    if key not in _HELD:
        _HELD[key] = RunFolderLock(folder, holder).acquire()
    return _HELD[key]


def _lock_exclusive(fd: int) -> None:
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock (Windows runs single writers as before)
        return
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def _read_holder(path: Path) -> str:
    try:
        record = json.loads(path.read_text(encoding="utf8"))
        return f"pid {record['pid']}, {record['holder']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "pid unknown"
