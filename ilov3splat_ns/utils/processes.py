"""Child processes that end with their parent: a killed runner leaves no training behind.

`run_child` starts a command whose process dies when the thread that started it does: on Linux through
PR_SET_PDEATHSIG (set by a two-line launcher right before it execs the command, so a parent with worker threads needs
no fork-time hook; the signal survives exec and catches even kill -9 of the parent). `children_end_with_this_process`
also turns SIGTERM and SIGHUP into a normal exit that terminates the running children (any platform), as Ctrl-C does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
from typing import IO, Iterator, List, Optional, Sequence, Set

_CHILDREN: Set[subprocess.Popen] = set()
_LOCK = threading.Lock()

# Runs in the child: ask for SIGTERM when the parent goes, give up if it is already gone, then become the command.
_LAUNCHER = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
    "os.getppid() == int(sys.argv[1]) or sys.exit(143)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def dying_with_parent(command: Sequence[str]) -> List[str]:
    """`command` wrapped so that its process gets SIGTERM when this one's starting thread ends (Linux; elsewhere
    the command as it is)."""
    if not sys.platform.startswith("linux"):
        return list(command)
    return [sys.executable, "-c", _LAUNCHER, str(os.getpid()), *command]


def run_child(command: Sequence[str], stdout: Optional[IO] = None, env: Optional[dict] = None) -> int:
    """Run `command` to its end as a child that dies with this process; returns its exit status."""
    process = subprocess.Popen(dying_with_parent(command), stdout=stdout, stderr=subprocess.STDOUT if stdout else None,
                               env=env)  # fmt: skip
    with _LOCK:
        _CHILDREN.add(process)
    try:
        return process.wait()
    finally:
        with _LOCK:
            _CHILDREN.discard(process)


def terminate_children(timeout: float = 10.0) -> None:
    """SIGTERM every running child of `run_child`, then SIGKILL the ones still alive after `timeout` seconds."""
    with _LOCK:
        children = list(_CHILDREN)
    for child in children:
        if child.poll() is None:
            child.terminate()
    for child in children:
        try:
            child.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


@contextlib.contextmanager
def exit_on_termination_signals() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise SystemExit(128 + signal) like Ctrl-C's KeyboardInterrupt, so that
    `finally` and `except BaseException` clean-ups run (temporary folders, children). Only the main thread can
    install signal handlers; elsewhere the block runs as it is."""
    previous = {}

    def leave(signum, frame):
        raise SystemExit(128 + signum)

    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
            if signum is not None:
                previous[signum] = signal.signal(signum, leave)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextlib.contextmanager
def children_end_with_this_process() -> Iterator[None]:
    """Within the block, SIGTERM / SIGHUP exit this process and, like Ctrl-C or any error, terminate the running
    children of `run_child` first."""
    with exit_on_termination_signals():
        try:
            yield
        finally:
            terminate_children()


def process_alive(pid: int) -> bool:
    """Whether a process with this id exists (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
