"""One way to fail: every console script runs through `run_cli`, nerfstudio's CLIs through `nerfstudio_boundary`.

A user-facing error (`Ilov3SplatError`) or an operating-system error (full disk, permission denied, a path under a
file) ends the command with one line on stderr, `error: <message>`, and exit status 2, with no traceback.
Set ILOV3SPLAT_TRACEBACK=1 to see the traceback instead. A bug (an `InternalError`, or in our console scripts any
other exception) keeps its traceback, followed by one line asking for a report, and exit status 1.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import os
import sys
import traceback
from typing import Any, Callable, Iterator, Optional, Sequence, Tuple, Type, TypeVar

from ilov3splat_ns.errors import Ilov3SplatError, InternalError

EXIT_BAD_INPUT = 2
"""Exit status for bad input (as argparse and tyro use for a bad flag)."""
EXIT_INTERNAL_ERROR = 1
"""Exit status for a bug (as Python's own for an uncaught exception)."""
REPORT_LINE = "internal error (a bug in ilov3splat-ns, not in your input): please report it with the traceback above"

ConfigT = TypeVar("ConfigT")

_OS_HINTS = {
    errno.ENOSPC: "the disk is full; free space or write elsewhere ({elsewhere})",
    errno.EDQUOT: "the disk quota is exceeded; free space or write elsewhere ({elsewhere})",
    errno.EACCES: "permission denied; fix the permissions or write elsewhere ({elsewhere})",
    errno.EPERM: "operation not permitted; fix the permissions or write elsewhere ({elsewhere})",
    errno.EROFS: "the file system is read-only; write elsewhere ({elsewhere})",
    errno.ENOTDIR: "a part of the path is a file, not a folder; choose another path",
    errno.EISDIR: "the path is a folder, not a file; choose another path",
    errno.EEXIST: "the path exists and is in the way; remove it or choose another path",
}


def os_error_message(err: OSError, elsewhere: str = "--output-dir") -> str:
    """One line for an OSError: the path, the errno's meaning and the fix.

    Args:
        elsewhere: how the command that failed writes elsewhere (its flag), for a full or read-only disk.
    """
    path = err.filename if err.filename is not None else "(no path)"
    hint = _OS_HINTS.get(err.errno or -1, "check the path").format(elsewhere=elsewhere)
    reason = (err.strerror or type(err).__name__).replace("\n", " ")
    return f"{path}: {reason}: {hint}"


def check_finite_options(config: Any, prefix: str = "--") -> None:
    """Every float option of a config dataclass (nested ones too) must be a finite number: `--threshold nan`
    would otherwise compare false everywhere and silently match nothing. Raises Ilov3SplatError naming the flag."""
    if not dataclasses.is_dataclass(config):
        return
    for field in dataclasses.fields(config):
        value = getattr(config, field.name, None)
        flag = prefix + field.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            # tyro.conf.OmitArgPrefixes on the field: its options are flat (`--threshold`, not `--selection.threshold`)
            check_finite_options(value, prefix if "OmitArgPrefixes" in str(field.type) else flag + ".")
            continue
        values = value if isinstance(value, (tuple, list)) else (value,)
        for item in values:
            if isinstance(item, float) and not math.isfinite(item):
                raise Ilov3SplatError(f"{flag} {value}: must be a finite number")


def user_error_message(err: BaseException) -> Optional[str]:
    """The one-line message of a user-facing error, or None for a bug (whose traceback should show)."""
    if isinstance(err, Ilov3SplatError):
        return str(err)
    if isinstance(err, OSError) and err.errno is not None:
        return os_error_message(err)
    return None


@contextlib.contextmanager
def one_line_errors(bugs: Tuple[Type[BaseException], ...] = (InternalError,)) -> Iterator[None]:
    """Turn user-facing errors raised inside into `error: ...` on stderr and exit status 2; the exceptions in `bugs`
    into their traceback, the report line and exit status 1."""
    try:
        yield
    except (Ilov3SplatError, OSError) as err:
        message = user_error_message(err)
        if message is None:
            if isinstance(err, bugs):
                _report_bug()
            raise
        if os.environ.get("ILOV3SPLAT_TRACEBACK"):
            raise
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT) from None
    except bugs:
        _report_bug()


def _report_bug() -> None:
    traceback.print_exc()
    print(REPORT_LINE, file=sys.stderr)
    raise SystemExit(EXIT_INTERNAL_ERROR) from None


def run_cli(
    main: Callable[[ConfigT], Any],
    config_type: Type[ConfigT],
    args: Optional[Sequence[str]] = None,
    tyro_config: Tuple[Any, ...] = (),
) -> None:
    """Parse `config_type` with tyro (a bad flag exits 2 with tyro's usage message), then run `main` with torch's
    threads chosen for a possibly busy CPU (`utils.threads`; OMP_NUM_THREADS wins)."""
    import tyro

    from ilov3splat_ns.utils.threads import apply_thread_policy

    config = tyro.cli(config_type, args=args, config=tyro_config or None)
    apply_thread_policy()
    with one_line_errors(bugs=(Exception,)):  # in our own scripts every other exception is ours
        check_finite_options(config)
        main(config)


def under_nerfstudio_cli() -> bool:
    """Whether this process is one of nerfstudio's CLIs (ns-train, ns-eval, ns-viewer, ...)."""
    return _under_nerfstudio_cli()


def _under_nerfstudio_cli() -> bool:
    """ns-train & co., also run as `python -m nerfstudio.scripts.train` (argv[0] is then that file)."""
    script = os.path.abspath(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    parts = script.replace("\\", "/").split("/")
    return os.path.basename(script).startswith("ns-") or parts[-3:-1] == ["nerfstudio", "scripts"]


@contextlib.contextmanager
def nerfstudio_boundary() -> Iterator[None]:
    """Where nerfstudio's CLIs (ns-train, ns-eval, ns-viewer, ...) call into our code (data manager and model
    setup): under those CLIs our errors read as in our own scripts; called from Python they propagate."""
    if not _under_nerfstudio_cli():
        yield
        return
    with one_line_errors():
        yield
