"""The package's two error bases: what the user can fix, and what is a bug of ours.

Every error a user can cause (a missing or stale cache, a wrong flag, malformed ground truth, an empty query) is an
`Ilov3SplatError` whose message is one line: the file or flag, what is wrong, and how to fix it; messages name no
source file. Console scripts turn it into `error: <message>` and exit status 2 (`ilov3splat_ns.utils.cli`).

An `InternalError` is an invariant between this package's own functions that failed (a tensor of the wrong shape
handed to a kernel, a decoder or a loss): no input the user gave can fix it. Console scripts keep its traceback and
ask for a report (exit status 1). Called from Python, both are ValueErrors, as a bad argument is.
"""

from __future__ import annotations


class Ilov3SplatError(ValueError):
    """Bad input or state that the user can fix; the message says how."""


class InternalError(ValueError):
    """A broken invariant of this package (a bug): wrong shapes or values passed between its own functions."""
