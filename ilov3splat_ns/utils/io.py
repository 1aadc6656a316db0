"""Atomic file writes: a reader never sees a half-written file, an interrupted writer leaves none behind.

Written files get the permissions a plain `open(path, "w")` would give (0666 minus the process umask), not the
0600 of `tempfile.mkstemp`, so a shared cache or result folder stays readable for colleagues.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import tempfile
import threading
from pathlib import Path
from typing import BinaryIO, Iterator, Optional, Union

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask (read by setting and restoring it; guarded against concurrent callers)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def default_file_mode() -> int:
    """Permission bits of a newly created regular file: 0666 minus the umask."""
    return 0o666 & ~current_umask()


@contextlib.contextmanager
def atomic_open(path: Union[str, Path]) -> Iterator[BinaryIO]:
    """A binary file to write `path` through: a temporary file in the same folder, synced and renamed over
    `path` when the block ends, removed if it raises. Lets large outputs be streamed rather than built in memory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, default_file_mode())  # mkstemp creates 0600
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(err, OSError) and err.filename is None and err.errno is not None:
            # write() and fsync() report a full disk without a path: name the file being written
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise


def atomic_write_bytes(path: Union[str, Path], data: bytes) -> None:
    """Write `data` to `path` atomically (see `atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


def atomic_write_text(path: Union[str, Path], text: str) -> None:
    """UTF-8 text version of `atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode("utf8"))


def check_output_dir(path: Union[str, Path], expected_bytes: int = 0, create: bool = True) -> Path:
    """Check, before expensive work, that `path` is (or can become) a writable folder with room for
    `expected_bytes`; raise the OSError a write would raise later (the CLI runner turns it into one line).

    Args:
        path: the output folder.
        expected_bytes: rough size of what will be written there (0: only check that something can be written).
        create: create the folder (and its parents) now.

    Raises:
        NotADirectoryError: `path` or one of its parents is a file. PermissionError / OSError(EROFS):
            the folder cannot be written. OSError(ENOSPC): less free space than `expected_bytes`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(path))
    existing = path
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(existing))
    if create:
        path.mkdir(parents=True, exist_ok=True)
        existing = path
    # A real write answers for permissions, read-only mounts and ACLs alike (os.access does not see EROFS).
    fd, probe = tempfile.mkstemp(dir=existing, prefix=".ilov3splat-write-check.", suffix=".tmp")
    os.close(fd)
    os.remove(probe)
    if expected_bytes > 0:
        free = free_bytes(existing)
        if free is not None and free < expected_bytes:
            raise OSError(
                errno.ENOSPC,
                f"{os.strerror(errno.ENOSPC)} (about {_megabytes(expected_bytes)} needed, {_megabytes(free)} free)",
                str(path),
            )
    return path


def free_bytes(path: Union[str, Path]) -> Optional[int]:
    """Free bytes on the file system holding `path` (None where it cannot be told)."""
    try:
        return int(shutil.disk_usage(path).free)
    except OSError:
        return None


def _megabytes(count: int) -> str:
    return f"{count / 2**20:.1f} MiB"


def file_slug(text: str, fallback: str = "query") -> str:
    """A file name for a query or category text: lower-case letters and digits, other runs of characters as "_",
    at most 60 characters ("red toy chair" -> red_toy_chair); `fallback` when nothing is left."""
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60] or fallback
