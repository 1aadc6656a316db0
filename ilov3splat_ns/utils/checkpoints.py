"""Our checkpoints load with torch's weights-only unpickler (torch >= 2.6's default), no environment variable.

nerfstudio 1.1.5 saves the optimiser and scheduler state as they are, and its exponential scheduler's learning
rates are numpy float64 scalars, which the weights-only unpickler refuses ("Unsupported global: GLOBAL
numpy.core.multiarray.scalar"). `register_safe_globals` allow-lists exactly what that needs (numpy's scalar
reconstructor and its numeric dtypes, plain data) and nothing that runs code; it never switches to unsafe loading.
It runs when the plugin is imported, which `ns-eval`, `ns-viewer`, `ns-render` and resuming `ns-train` do through
the `nerfstudio.method_configs` entry point.

`check_checkpoint_file` reads a checkpoint's zip archive through once before torch does: a truncated or partly
overwritten file (a full disk, a killed copy) is one line naming it instead of torch's reader traceback, and damaged
tensor bytes, which torch would load as they are, are caught by the archive's checksums.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import List, Tuple

import numpy as np

from ilov3splat_ns.errors import Ilov3SplatError

# Names under which numpy's scalar reconstructor is pickled: numpy 1.x writes numpy.core, numpy 2.x numpy._core.
_SCALAR_NAMES = ("numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar")
# Numeric scalar types a learning rate, step or statistic may have.
_NUMERIC_TYPES = (np.float16, np.float32, np.float64, np.int8, np.int16, np.int32, np.int64, np.uint8, np.bool_)

_registered = False


def _scalar_reconstructor():
    try:
        return np._core.multiarray.scalar  # numpy >= 2
    except AttributeError:
        return np.core.multiarray.scalar


def checkpoint_safe_globals() -> List[object]:
    """What torch.serialization.add_safe_globals receives: the scalar reconstructor (under both pickled names),
    np.dtype and the dtype classes of numeric scalars."""
    scalar = _scalar_reconstructor()
    entries: List[object] = [(scalar, name) for name in _SCALAR_NAMES]
    entries.append(np.dtype)
    # numpy >= 1.25 pickles a dtype through its class (numpy.dtypes.Float64DType); older numpy through np.dtype.
    entries += sorted({type(np.dtype(t)) for t in _NUMERIC_TYPES} - {np.dtype}, key=lambda c: c.__name__)
    return entries


def register_safe_globals() -> Tuple[object, ...]:
    """Allow-list the numpy scalars of nerfstudio checkpoints with torch's weights-only loader (once)."""
    global _registered
    entries = tuple(checkpoint_safe_globals())
    if not _registered:
        import torch.serialization

        torch.serialization.add_safe_globals(list(entries))
        _registered = True
    return entries


class CheckpointFileError(Ilov3SplatError):
    """A checkpoint file is truncated or damaged; the message names it and the fix."""


def check_checkpoint_file(path: Path) -> Path:
    """Raise CheckpointFileError unless `path` is a complete torch checkpoint (a zip archive whose every member
    matches its CRC-32); reads the file once."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
        reason = f"{damaged} fails its checksum" if damaged is not None else None
    except (zipfile.BadZipFile, EOFError, ValueError) as err:  # truncated: no central directory; bad headers
        reason = f"{type(err).__name__}: {err}"
    if reason is not None:
        raise CheckpointFileError(f"{path}: truncated or damaged checkpoint ({reason}); restore it from a copy, or "
                                  f"delete it to open the run's previous step-*.ckpt, or retrain")  # fmt: skip
    return path
