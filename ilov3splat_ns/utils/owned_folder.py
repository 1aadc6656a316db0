"""Output folders a command may replace files in: only its own, recognised by an ownership marker.

A command that writes a folder of fixed file names (the object map, query answers) overwrites earlier outputs of
the same names and removes stale ones of its own. Pointed at a folder of other files (a typo, `--output-dir ~`,
another command's output) it must change nothing. `claim_output_folder` decides that once, before any work:

- a missing or empty folder is created and claimed: `.ilov3splat-output.json` records the command;
- a folder with the marker of the same command is this command's earlier output: it may be replaced;
- anything else (other files, another command's marker, a file) is refused with one line, nothing changed.

Folders written before the marker existed are recognised by a `legacy` test (e.g. the map's manifest) and claimed.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Callable, Optional, Union

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_write_text, check_output_dir

OWNER_FILE = ".ilov3splat-output.json"
"""The ownership marker in a folder a command writes (JSON: {"written_by": command})."""


class NotOurFolderError(Ilov3SplatError):
    """An output folder holds files this command did not write; nothing was changed."""


def folder_owner(folder: Union[str, Path]) -> Optional[str]:
    """The command recorded in the folder's marker (None without a readable marker)."""
    try:
        return str(json.loads((Path(folder) / OWNER_FILE).read_text(encoding="utf8"))["written_by"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def claim_output_folder(
    folder: Union[str, Path],
    command: str,
    flag: str = "--output-dir",
    legacy: Optional[Callable[[Path], bool]] = None,
) -> Path:
    """Make `folder` an output folder of `command`, or refuse (before anything is written or loaded).

    Args:
        folder: the output folder.
        command: the console script that writes it (recorded in the marker; an equal one may replace files).
        flag: the option that chose the folder, named in the error.
        legacy: recognises this command's output written before markers existed.

    Raises:
        NotOurFolderError: the folder holds other files or another command's output.
        OSError: it is a file, under a file, or not writable (`check_output_dir`).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(folder))
    owner = folder_owner(folder) if folder.is_dir() else None
    if owner is not None and owner != command:
        raise NotOurFolderError(f"{flag} {folder}: holds the output of {owner}, not of {command}; choose another "
                                f"folder (nothing was changed)")  # fmt: skip
    if owner is None and folder.is_dir() and any(folder.iterdir()) and not (legacy is not None and legacy(folder)):
        raise NotOurFolderError(f"{flag} {folder}: exists and holds files {command} did not write; choose a new or "
                                f"empty folder (nothing was changed)")  # fmt: skip
    check_output_dir(folder)
    if owner is None:
        atomic_write_text(folder / OWNER_FILE, json.dumps({"written_by": command}) + "\n")
    return folder
