"""What the preprocessing tests compare caches by: the stage names and every cache file's bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

STAGES = ("masks", "clip", "pyramid", "dino")
"""The preprocessing stages, in order."""


def cache_files(scene: Path) -> dict:
    """Every cache file's bytes (the PCA's arrays: its zip records a time stamp)."""
    root = scene / "ilov3splat_cache"
    files = {}
    for path in sorted(root.rglob("*")):
        if path.name == "_pca.npz":
            with np.load(path) as data:
                files[str(path.relative_to(root))] = {k: data[k].tobytes() for k in data.files}
        elif path.is_file() and path.name != "manifest.json":
            files[str(path.relative_to(root))] = path.read_bytes()
    return files
