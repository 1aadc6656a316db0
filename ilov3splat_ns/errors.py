"""The package's one error base class for user-facing errors.

Every error a user can cause (a missing or stale cache, a wrong flag, malformed ground truth, an empty query) is an
`Ilov3SplatError` whose message is one line: the file or flag, what is wrong, and how to fix it; messages name no
source file. Console scripts turn it into `error: <message>` and exit status 2 (`ilov3splat_ns.utils.cli`).
It subclasses ValueError so that callers catching bad input the standard way keep working.
"""

from __future__ import annotations


class Ilov3SplatError(ValueError):
    """Bad input or state that the user can fix; the message says how."""
