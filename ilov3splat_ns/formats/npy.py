"""Plain .npy files without pickles: header checks, read-only memory maps and atomic writes.

The cache's arrays (and LangSplat's) are read through these, so a truncated, padded or pickled file is refused in
one line naming it instead of failing deep inside numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ilov3splat_ns.formats.cache_layout import CacheError, CacheNotFoundError
from ilov3splat_ns.utils.io import atomic_open


@dataclass(frozen=True)
class NpyHeader:
    """Shape, dtype and data offset of an .npy file, read without touching its data."""

    shape: Tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool
    offset: int


def read_npy_header(path: Path) -> NpyHeader:
    """Read and check the header of an .npy file (including that the file holds all the data it declares).

    Raises:
        CacheNotFoundError: missing file. CacheError: not a readable plain-array .npy, or truncated.
    """
    path = Path(path)
    if not path.is_file():
        raise CacheNotFoundError(f"{path}: file not found")
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran_order, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran_order, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
            offset = f.tell()
    except (ValueError, OSError, EOFError, SyntaxError) as err:
        raise CacheError(f"{path}: corrupt .npy file ({err})") from None
    if dtype.hasobject:
        raise CacheError(f"{path}: holds Python objects (pickle), which the cache never reads")
    expected_size = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    actual_size = path.stat().st_size
    if actual_size != expected_size:
        raise CacheError(
            f"{path}: corrupt .npy file (truncated or padded: {actual_size} bytes, header declares {expected_size})"
        )
    return NpyHeader(tuple(int(s) for s in shape), dtype, bool(fortran_order), offset)


def memmap_npy(path: Path, header: Optional[NpyHeader] = None) -> np.ndarray:
    """Memory-map an .npy read-only (np.memmap). Empty arrays cannot be mapped; they are returned as ndarrays."""
    header = header or read_npy_header(path)
    if int(np.prod(header.shape, dtype=np.int64)) == 0:
        return np.zeros(header.shape, dtype=header.dtype)
    return np.memmap(
        path,
        dtype=header.dtype,
        mode="r",
        offset=header.offset,
        shape=header.shape,
        order="F" if header.fortran_order else "C",
    )


def atomic_save_npy(path: Path, array: np.ndarray) -> None:
    """Write `array` as an uncompressed, pickle-free .npy through a temporary file and an atomic rename."""
    with atomic_open(path) as f:
        np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)


def all_finite(array: np.ndarray, chunk_bytes: int = 1 << 26) -> bool:
    """np.isfinite(array).all() in bounded memory (memory-mapped files are paged in chunk by chunk)."""
    flat = array.reshape(-1)
    step = max(1, chunk_bytes // max(1, flat.itemsize))
    return all(bool(np.isfinite(flat[i : i + step]).all()) for i in range(0, flat.shape[0], step))
