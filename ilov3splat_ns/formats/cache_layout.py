"""The semantic cache's layout v2 (docs/cache_layout.md): names, stages, dtypes, the errors and the rules that
the reader (`cache_reader.py`) and the writer (`cache_writer.py`) share.

    SCENE/ilov3splat_cache/
        manifest.json            format, version, producer, dims, text encoder, per-stage config + hash, views
        masks/<stem>.npy         int16|int32 [H, W]          "whole"-mask id per pixel, -1 = no mask
        clip/<stem>.npy          float16 [K, D]              unit CLIP embedding of mask k (row k <-> id k)
        pyramid/<stem>.npy       float16 [S, gh, gw, D]      optional: CLIP of square tiles at S scales
        dino/<stem>.npy          float16 [h, w, Dd]          optional: low-resolution dense DINO features
        <stage>/_stage.json      config + hash of the files in that folder (resume / invalidation)
        _shards/<i>-of-<n>.json  while --shard jobs run: the settings of each (removed by the finalize run)

Every array is an uncompressed .npy without pickles (`npy.py`), so the reader memory-maps it: opening a 300-view
1080p scene reads the manifest only, and a view's pixels are paged in when indexed.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ilov3splat_ns.errors import Ilov3SplatError

if TYPE_CHECKING:
    from ilov3splat_ns.formats.npy import NpyHeader

CACHE_FORMAT = "ilov3splat-cache"
CACHE_VERSION = 2
"""2: the manifest records the text encoder that matches its language targets."""
DEFAULT_CACHE_DIR_NAME = "ilov3splat_cache"
MANIFEST_NAME = "manifest.json"
STAGE_RECORD_NAME = "_stage.json"
SHARDS_DIR_NAME = "_shards"
"""Folder of the settings each --shard job ran with, until the finalize run writes the manifest."""

STAGES = ("masks", "clip", "pyramid", "dino")
REQUIRED_STAGES = ("masks", "clip")
OPTIONAL_STAGES = ("pyramid", "dino")
STAGE_DEPENDENCIES: Dict[str, Tuple[str, ...]] = {"clip": ("masks",)}
"""A stage whose files index another stage's (clip row k <-> mask id k) is stale when that stage changes."""

MASK_DTYPES = (np.dtype(np.int16), np.dtype(np.int32))
FEATURE_DTYPE = np.dtype(np.float16)

PREPROCESS_COMMAND = "ilov3splat-preprocess"
ORACLE_COMMAND = "ilov3splat-oracle-cache"

_STEM_PATTERN = re.compile(r"[^/\\\x00]+")


class CacheError(Ilov3SplatError):
    """A semantic cache is missing, stale or malformed; the message names the file/view and the fix."""


class CacheNotFoundError(CacheError, FileNotFoundError):
    """A semantic cache, or one of its files, does not exist."""


def build_command(scene_dir: Union[str, Path], producer: Optional[str] = None) -> str:
    """The command that (re)builds the cache of `scene_dir`, for error messages."""
    scene_dir = Path(scene_dir)
    if producer == "oracle":
        return f"`{ORACLE_COMMAND} --data {scene_dir}`"
    if producer is None and (scene_dir / "instances.json").is_file():
        return (
            f"`{PREPROCESS_COMMAND} --data {scene_dir}` (or `{ORACLE_COMMAND} --data {scene_dir}` for a "
            f"synthetic scene with ground truth)"
        )
    return f"`{PREPROCESS_COMMAND} --data {scene_dir}`"


PRODUCER_COMMANDS = {"preprocess": f"{PREPROCESS_COMMAND} (SAM/CLIP/DINO)", "oracle": f"{ORACLE_COMMAND} (synthetic)"}


def producer_description(producer: Optional[str]) -> str:
    """How a producer is named in messages: its command."""
    if producer is None:
        return "an unknown producer"
    return PRODUCER_COMMANDS.get(producer, f"producer '{producer}'")


def image_fingerprint(path: Path) -> Optional[Dict[str, int]]:
    """{"width", "height", "bytes"} of an image file, read from its header only (None when it cannot be read)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            width, height = image.size
        return {"width": int(width), "height": int(height), "bytes": int(Path(path).stat().st_size)}
    except (OSError, UnidentifiedImageError, ValueError):
        return None


def scene_fingerprint(scene_dir: Path, images: Mapping[str, Path]) -> Dict[str, Dict[str, Any]]:
    """What a cache records about the scene it was built for: per view stem, the image file (relative to the
    scene), its pixel size and its byte size. Cheap (file headers and stat only); images that cannot be read are
    left out."""
    record: Dict[str, Dict[str, Any]] = {}
    for stem, path in images.items():
        fingerprint = image_fingerprint(Path(path))
        if fingerprint is None:
            continue
        try:
            name = str(Path(path).resolve().relative_to(Path(scene_dir).resolve()))
        except ValueError:
            name = str(path)
        record[stem] = {"image": name, **fingerprint}
    return record


def grid_shape(height: int, width: int, long_side: int) -> Tuple[int, int]:
    """(rows, cols) of a grid with `long_side` cells along the image's longer side, the other in proportion, at
    most one per pixel: the pyramid's tile-centre grid and the oracle's DINO grid (every producer uses this rule)."""
    if width >= height:
        cols = min(long_side, width)
        rows = min(height, max(1, round(cols * height / width)))
    else:
        rows = min(long_side, height)
        cols = min(width, max(1, round(rows * width / height)))
    return rows, cols


def config_hash(config: Mapping[str, Any], depends_on: Optional[Mapping[str, str]] = None) -> str:
    """Stable short hash of a JSON-serialisable stage config (and of the hashes of the stages it indexes)."""
    payload = {"config": config, "depends_on": dict(depends_on or {})}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=json_default)
    return hashlib.sha256(text.encode("utf8")).hexdigest()[:16]


def json_default(value: Any) -> Any:
    """`json.dumps` default of stage configs and manifests: numpy scalars and arrays, tuples, paths."""
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.ndarray, tuple)):
        return list(value.tolist() if isinstance(value, np.ndarray) else value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def check_stem(stem: str) -> str:
    """A view key must be a plain file-name stem (it names files in every stage folder)."""
    if not isinstance(stem, str) or not _STEM_PATTERN.fullmatch(stem) or stem in (".", "..") or stem.startswith("_"):
        raise CacheError(
            f"invalid view name {stem!r}: use the image file name without extension (no '/', no leading '_')"
        )
    return stem


def transforms_frame_paths(scene_dir: Path) -> Optional[List[Path]]:
    """Image paths of the frames of SCENE/transforms.json in order, as written there (None without the file).

    Raises CacheError naming the file when its frames' ``file_path`` cannot be read."""
    transforms = Path(scene_dir) / "transforms.json"
    if not transforms.is_file():
        return None
    try:
        frames = json.loads(transforms.read_text(encoding="utf8"))["frames"]
        return [Path(scene_dir) / frame["file_path"] for frame in frames]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
        raise CacheError(f"{transforms}: cannot read the frames' file_path ({type(err).__name__}: {err})") from None


def expected_stage_layout(
    stage: str,
    view_entry: Mapping[str, Any],
    clip_dim: int,
    dino_dim: Optional[int],
    pyramid_scales: Optional[Sequence[float]],
) -> Tuple[Tuple[Optional[int], ...], Tuple[np.dtype, ...]]:
    """Expected shape (None = any size) and allowed dtypes of one stage file of a view."""
    if stage == "masks":
        return (int(view_entry["height"]), int(view_entry["width"])), MASK_DTYPES
    if stage == "clip":
        return (int(view_entry["num_masks"]), clip_dim), (FEATURE_DTYPE,)
    if stage == "pyramid":
        assert pyramid_scales is not None
        return (len(pyramid_scales), None, None, clip_dim), (FEATURE_DTYPE,)
    if stage == "dino":
        return (None, None, dino_dim), (FEATURE_DTYPE,)
    raise CacheError(f"unknown cache stage '{stage}'; stages are {', '.join(STAGES)}")


def layout_problem(header: "NpyHeader", shape: Sequence[Optional[int]], dtypes: Sequence[np.dtype]) -> str:
    if header.dtype not in dtypes:
        return f"has dtype {header.dtype}, expected {' or '.join(str(d) for d in dtypes)}"
    if len(header.shape) != len(shape) or any(e is not None and e != s for s, e in zip(header.shape, shape)):
        pretty = "[" + ", ".join("*" if e is None else str(e) for e in shape) + "]"
        return f"has shape {list(header.shape)}, expected {pretty}"
    if any(s == 0 for s, e in zip(header.shape, shape) if e is None):
        return f"has an empty dimension (shape {list(header.shape)})"
    return ""


def valid_pyramid_scales(scales: Sequence[float]) -> bool:
    """Pyramid tile scales must be a non-empty, strictly increasing list in (0, 1]."""
    return bool(scales) and all(0 < s <= 1 for s in scales) and all(b > a for a, b in zip(scales, scales[1:]))


def read_stage_record(path: Path) -> Optional[Dict[str, Any]]:
    """A JSON object file (a stage record, a manifest), or None when it is missing or unreadable."""
    try:
        record = json.loads(path.read_text(encoding="utf8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None
