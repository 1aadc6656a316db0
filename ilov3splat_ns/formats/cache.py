"""Versioned on-disk semantic cache of a scene: layout, a resumable writer and a lazy, validating reader.

Layout v2 (full description in docs/cache_layout.md), inside the scene folder:

    SCENE/ilov3splat_cache/
        manifest.json            format, version, producer, dims, text encoder, per-stage config + hash, views
        masks/<stem>.npy         int16|int32 [H, W]          "whole"-mask id per pixel, -1 = no mask
        clip/<stem>.npy          float16 [K, D]              unit CLIP embedding of mask k (row k <-> id k)
        pyramid/<stem>.npy       float16 [S, gh, gw, D]      optional: CLIP of square tiles at S scales
        dino/<stem>.npy          float16 [h, w, Dd]          optional: low-resolution dense DINO features
        <stage>/_stage.json      config + hash of the files in that folder (resume / invalidation)

Every array is an uncompressed .npy without pickles, so the reader memory-maps it: opening a 300-view 1080p
scene reads the manifest only, and a view's pixels are paged in when indexed.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Protocol, Sequence, Tuple, Union, runtime_checkable

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_open, atomic_write_text

CACHE_FORMAT = "ilov3splat-cache"
CACHE_VERSION = 2
"""2: the manifest records the text encoder that matches its language targets."""
DEFAULT_CACHE_DIR_NAME = "ilov3splat_cache"
MANIFEST_NAME = "manifest.json"
SEMANTICS_METADATA_KEY = "ilov3splat_semantics"
"""Key of the `SemanticsRecord` in nerfstudio's dataset metadata (data manager -> model)."""
STAGE_RECORD_NAME = "_stage.json"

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
_UNIT_NORM_TOLERANCE = 1e-2  # float16 rounding of a unit 512-d vector moves its norm by ~1e-4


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


def expected_cache_bytes(
    view_sizes: Iterable[Tuple[int, int]],
    clip_dim: int,
    dino_dim: int,
    pyramid_scales: int = 0,
    pyramid_grid_long_side: int = 32,
    dino_long_side: int = 0,
    masks_per_view: int = 64,
) -> int:
    """Rough size in bytes of a cache of views of (H, W): the up-front free-space check of the producers."""
    total = 0
    for height, width in view_sizes:
        total += 2 * height * width + 2 * masks_per_view * clip_dim + 4096  # masks, clip rows, headers
        if pyramid_scales:
            gh, gw = grid_shape(height, width, pyramid_grid_long_side)
            total += 2 * pyramid_scales * gh * gw * clip_dim
        if dino_long_side:
            h, w = grid_shape(height, width, dino_long_side)
            total += 2 * h * w * dino_dim
    return total


def config_hash(config: Mapping[str, Any], depends_on: Optional[Mapping[str, str]] = None) -> str:
    """Stable short hash of a JSON-serialisable stage config (and of the hashes of the stages it indexes)."""
    payload = {"config": config, "depends_on": dict(depends_on or {})}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.sha256(text.encode("utf8")).hexdigest()[:16]


def _json_default(value: Any) -> Any:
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


# --------------------------------------------------------------------------------------------------------------
# .npy helpers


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


# --------------------------------------------------------------------------------------------------------------
# One view


@dataclass(frozen=True)
class ViewCache:
    """Semantic data of one view. Arrays are memory-mapped (np.memmap) where the source allows it.

    Pixel convention shared by every array: normalised image coordinates (u, v) in [0, 1]², u along the width,
    with pixel (row i, col j) of an H×W image covering [j/W, (j+1)/W) × [i/H, (i+1)/H).
    """

    stem: str
    """View key: the image file name without extension."""
    height: int
    """H, the height of the mask map (the image size the cache was built at)."""
    width: int
    """W, the width of the mask map."""
    masks: np.ndarray
    """[H, W] int16/int32 "whole"-mask id per pixel, -1 = no mask."""
    clip: np.ndarray
    """[K, D] float16 (float32 for LangSplat files) unit CLIP embedding of each mask; row k <-> mask id k."""
    pyramid: Optional[np.ndarray] = None
    """[S, gh, gw, D] float16 CLIP embeddings of square tiles, tile (i, j) centred at ((j+.5)/gw, (i+.5)/gh);
    all-zero rows mean "no embedding". None when the cache has no pyramid stage."""
    pyramid_scales: Optional[Tuple[float, ...]] = None
    """[S] increasing tile sides as fractions of the image height (LERF's tile_ratio convention)."""
    dino: Optional[np.ndarray] = None
    """[h, w, Dd] float16 low-resolution dense DINO features, cell (i, j) centred at ((j+.5)/w, (i+.5)/h)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """The manifest's entry of this view (height, width, num_masks and producer extras, e.g. instance_ids)."""
    location: str = ""
    """Where the data came from, for error messages."""
    rebuild_command: str = ""
    """The command that rebuilds the cache, for error messages."""

    @property
    def num_masks(self) -> int:
        """K, the number of masks (rows of `clip`)."""
        return int(self.clip.shape[0])

    @property
    def clip_dim(self) -> int:
        """D, the CLIP embedding dimension."""
        return int(self.clip.shape[1])

    @property
    def dino_dim(self) -> Optional[int]:
        """Dd, the DINO feature dimension, or None without a dino stage."""
        return None if self.dino is None else int(self.dino.shape[-1])


@runtime_checkable
class SemanticSource(Protocol):
    """What the data manager needs from a per-view semantic store (`SemanticCache`, `LangSplatCache`)."""

    producer: str
    synthetic: bool

    @property
    def clip_dim(self) -> int: ...

    @property
    def dino_dim(self) -> Optional[int]: ...

    @property
    def text_encoder(self) -> TextEncoderSpec: ...

    @property
    def location(self) -> Path: ...

    @property
    def rebuild_command(self) -> str: ...

    def key_for_image(self, image_filename: Union[str, Path]) -> str: ...

    def has_view(self, stem: str) -> bool: ...

    def view_size(self, stem: str) -> Tuple[int, int]: ...

    def validate_view(self, stem: str) -> None: ...

    def view(self, stem: str) -> ViewCache: ...


@dataclass(frozen=True)
class SemanticsRecord:
    """What a consumer of the semantic cache needs, as its producer recorded it.

    The data manager builds it from the cache it opened and hands it to the model (nerfstudio's dataset
    metadata); the model sizes its heads from it and keeps it in every checkpoint, so queries, evaluation and the
    viewer know the cache and the text encoder a run was trained with.
    """

    producer: str
    """Who wrote the cache: "preprocess", "oracle" or "langsplat"."""
    cache_dir_name: str
    """The cache's folder inside the scene."""
    clip_dim: int
    """D of the language targets."""
    dino_dim: Optional[int]
    """D of the DINO targets, None when the cache has no DINO stage."""
    synthetic: bool
    """Whether the semantics come from ground truth (oracle) rather than foundation models."""
    text_encoder: TextEncoderSpec
    """The text encoder whose embeddings match the language targets."""

    @classmethod
    def of(cls, source: "SemanticSource") -> "SemanticsRecord":
        return cls(source.producer, source.location.name, source.clip_dim, source.dino_dim, source.synthetic,
                   source.text_encoder)  # fmt: skip

    def to_json(self) -> Dict[str, Any]:
        return {"producer": self.producer, "cache_dir_name": self.cache_dir_name, "clip_dim": self.clip_dim,
                "dino_dim": self.dino_dim, "synthetic": self.synthetic,
                "text_encoder": self.text_encoder.to_json()}  # fmt: skip

    @classmethod
    def from_json(cls, data: Any, where: str) -> "SemanticsRecord":
        if not isinstance(data, Mapping):
            raise CacheError(f"{where}: the semantics record must be an object")
        try:
            dino_dim = data["dino_dim"]
            return cls(str(data["producer"]), str(data["cache_dir_name"]), int(data["clip_dim"]),
                       None if dino_dim is None else int(dino_dim), bool(data["synthetic"]),
                       TextEncoderSpec.from_json(data["text_encoder"], where))  # fmt: skip
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, TextEncoderError):
                raise
            raise CacheError(f"{where}: malformed semantics record ({type(err).__name__}: {err})") from None


# --------------------------------------------------------------------------------------------------------------
# Reader


class SemanticCache:
    """Reader of a layout-v1 cache. Opening reads the manifest only; `view` memory-maps one view's files."""

    def __init__(self, root: Path, manifest: Mapping[str, Any], scene_dir: Optional[Path] = None):
        self.root = Path(root)
        self.scene_dir = Path(scene_dir) if scene_dir is not None else self.root.parent
        self.manifest = manifest
        self.producer: str = manifest["producer"]
        self.synthetic: bool = bool(manifest["synthetic"])
        self.stages: Dict[str, Mapping[str, Any]] = dict(manifest["stages"])
        self.views: Dict[str, Mapping[str, Any]] = dict(manifest["views"])
        self._clip_dim = int(manifest["clip_dim"])
        self._dino_dim = int(manifest["dino_dim"]) if "dino" in self.stages else None
        self._text_encoder = TextEncoderSpec.from_json(manifest["text_encoder"], str(self.root / MANIFEST_NAME))
        self.pyramid_scales: Optional[Tuple[float, ...]] = (
            tuple(float(s) for s in self.stages["pyramid"]["scales"]) if "pyramid" in self.stages else None
        )
        # Checked headers by (stage, stem): the data manager validates every view at setup and then opens one
        # per training step, which should not re-read and re-check its files each time.
        self._headers: Dict[Tuple[str, str], NpyHeader] = {}

    # ---- opening

    @classmethod
    def open(cls, scene_dir: Union[str, Path], cache_dir_name: str = DEFAULT_CACHE_DIR_NAME) -> "SemanticCache":
        """Open SCENE/<cache_dir_name>/ and validate its manifest (format, version, stages, views).

        Raises:
            CacheNotFoundError: no manifest (never built, or a build is in progress / was interrupted).
            CacheError: unreadable, stale or wrong-version manifest.
        """
        scene_dir = Path(scene_dir)
        root = scene_dir / cache_dir_name
        path = root / MANIFEST_NAME
        if not path.is_file():
            state = "an unfinished build (no manifest yet)" if root.is_dir() else "no semantic cache"
            raise CacheNotFoundError(f"{path}: not found ({state}); build it with {build_command(scene_dir)}")
        try:
            manifest = json.loads(path.read_text(encoding="utf8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise CacheError(f"{path}: corrupt manifest ({err}); rebuild with {build_command(scene_dir)}") from None
        _validate_manifest(manifest, path, scene_dir)
        cache = cls(root, manifest, scene_dir)
        cache._check_stage_records()
        return cache

    def _check_stage_records(self) -> None:
        """Every stage folder must still hold the files the manifest describes (not a later, unfinished run's)."""
        for stage, entry in self.stages.items():
            record_path = self.root / stage / STAGE_RECORD_NAME
            record = _read_stage_record(record_path)
            if record is None or record.get("config_hash") != entry["config_hash"]:
                raise CacheError(
                    f"{record_path}: stage '{stage}' was changed after the manifest was written (stale cache); "
                    f"rebuild with {self.rebuild_command}"
                )

    # ---- SemanticSource

    @property
    def clip_dim(self) -> int:
        return self._clip_dim

    @property
    def dino_dim(self) -> Optional[int]:
        return self._dino_dim

    @property
    def text_encoder(self) -> TextEncoderSpec:
        """The text encoder the producer recorded (matches the clip and pyramid embeddings)."""
        return self._text_encoder

    @property
    def location(self) -> Path:
        return self.root

    @property
    def rebuild_command(self) -> str:
        return build_command(self.scene_dir, self.producer)

    @property
    def stems(self) -> List[str]:
        """View keys, sorted."""
        return sorted(self.views)

    def key_for_image(self, image_filename: Union[str, Path]) -> str:
        """View key of an image file: its name without the last extension."""
        return Path(image_filename).stem

    def has_view(self, stem: str) -> bool:
        return stem in self.views

    def view_size(self, stem: str) -> Tuple[int, int]:
        """(H, W) the view's cache was built at."""
        entry = self._entry(stem)
        return int(entry["height"]), int(entry["width"])

    def stage_path(self, stage: str, stem: str) -> Path:
        return self.root / stage / f"{stem}.npy"

    def validate_view(self, stem: str) -> None:
        """Check a view's files exist and have the manifest's shapes and dtypes (reads headers only)."""
        for stage in self.stages:
            self._check_header(stage, stem)

    def view(self, stem: str) -> ViewCache:
        """Memory-map one view's arrays after checking their headers against the manifest."""
        arrays = {}
        for stage in self.stages:
            header = self._check_header(stage, stem)
            arrays[stage] = memmap_npy(self.stage_path(stage, stem), header)
        entry = self._entry(stem)
        return ViewCache(
            stem=stem,
            height=int(entry["height"]),
            width=int(entry["width"]),
            masks=arrays["masks"],
            clip=arrays["clip"],
            pyramid=arrays.get("pyramid"),
            pyramid_scales=self.pyramid_scales,
            dino=arrays.get("dino"),
            metadata=dict(entry),
            location=str(self.stage_path("masks", stem)),
            rebuild_command=self.rebuild_command,
        )

    # ---- internals

    def _entry(self, stem: str) -> Mapping[str, Any]:
        if stem not in self.views:
            raise CacheNotFoundError(
                f"view '{stem}' is not in the semantic cache {self.root} ({len(self.views)} views, built for other "
                f"images?); rebuild with {self.rebuild_command}"
            )
        return self.views[stem]

    def _check_header(self, stage: str, stem: str) -> NpyHeader:
        if (stage, stem) in self._headers:
            return self._headers[stage, stem]
        entry = self._entry(stem)
        path = self.stage_path(stage, stem)
        fix = f"rebuild with {self.rebuild_command}"
        try:
            header = read_npy_header(path)
        except CacheNotFoundError:
            raise CacheNotFoundError(f"{path}: missing {stage} file of view '{stem}'; {fix}") from None
        except CacheError as err:
            raise CacheError(f"{err}; view '{stem}'; {fix}") from None
        expected = expected_stage_layout(stage, entry, self._clip_dim, self._dino_dim, self.pyramid_scales)
        problem = _layout_problem(header, *expected)
        if problem:
            raise CacheError(f"{path}: {stage} of view '{stem}' {problem}; {fix}")
        if header.dtype.kind == "f" and not _all_finite(memmap_npy(path, header)):
            # NaN/Inf targets would silently train no language on those pixels; checked once per file.
            raise CacheError(f"{path}: {stage} of view '{stem}' holds non-finite values (NaN or Inf); {fix}")
        self._headers[stage, stem] = header
        return header

    def check_scene(self, images: Mapping[str, Path]) -> None:
        """Refuse a cache built for other images (copied from another scene, or images replaced since).

        Args:
            images: view stem -> the scene's image file now (the original images, as in transforms.json).

        Raises:
            CacheError: an image's pixel size or byte size differs from what the producer recorded. Caches
                written before the record existed are not checked.
        """
        record = self.manifest.get("scene")
        if not isinstance(record, dict):
            return
        for stem, path in images.items():
            built = record.get(stem)
            if not isinstance(built, dict):
                continue
            now = image_fingerprint(Path(path))
            if now is None:
                continue
            if any(now[k] != built.get(k) for k in ("width", "height", "bytes")):
                raise CacheError(
                    f"{self.root / MANIFEST_NAME}: built for other images (view '{stem}': {path} is "
                    f"{now['width']}x{now['height']}, {now['bytes']} bytes; the cache was built from "
                    f"{built.get('width')}x{built.get('height')}, {built.get('bytes')} bytes): copied from another "
                    f"scene or the images changed; rebuild with {self.rebuild_command} --overwrite"
                )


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


def _layout_problem(header: NpyHeader, shape: Sequence[Optional[int]], dtypes: Sequence[np.dtype]) -> str:
    if header.dtype not in dtypes:
        return f"has dtype {header.dtype}, expected {' or '.join(str(d) for d in dtypes)}"
    if len(header.shape) != len(shape) or any(e is not None and e != s for s, e in zip(header.shape, shape)):
        pretty = "[" + ", ".join("*" if e is None else str(e) for e in shape) + "]"
        return f"has shape {list(header.shape)}, expected {pretty}"
    if any(s == 0 for s, e in zip(header.shape, shape) if e is None):
        return f"has an empty dimension (shape {list(header.shape)})"
    return ""


def _all_finite(array: np.ndarray, chunk_bytes: int = 1 << 26) -> bool:
    """np.isfinite(array).all() in bounded memory (memory-mapped files are paged in chunk by chunk)."""
    flat = array.reshape(-1)
    step = max(1, chunk_bytes // max(1, flat.itemsize))
    return all(bool(np.isfinite(flat[i : i + step]).all()) for i in range(0, flat.shape[0], step))


def _valid_pyramid_scales(scales: Sequence[float]) -> bool:
    """Pyramid tile scales must be a non-empty, strictly increasing list in (0, 1]."""
    return bool(scales) and all(0 < s <= 1 for s in scales) and all(b > a for a, b in zip(scales, scales[1:]))


def _validate_manifest(manifest: Any, path: Path, scene_dir: Path) -> None:
    def fail(problem: str, producer: Optional[str] = None) -> None:
        raise CacheError(f"{path}: {problem}; rebuild with {build_command(scene_dir, producer)}")

    if not isinstance(manifest, dict) or manifest.get("format") != CACHE_FORMAT:
        fail(f"not an {CACHE_FORMAT} manifest")
    producer = manifest.get("producer")
    if not isinstance(producer, str):
        fail("'producer' must be a string")
    if manifest.get("version") != CACHE_VERSION:
        fail(f"cache version {manifest.get('version')!r}, this code reads version {CACHE_VERSION}", producer)
    for key in ("clip_dim", "dino_dim"):
        if not isinstance(manifest.get(key), int) or manifest[key] <= 0:
            fail(f"'{key}' must be a positive integer", producer)
    if not isinstance(manifest.get("synthetic"), bool):
        fail("'synthetic' must be true or false", producer)
    try:
        spec = TextEncoderSpec.from_json(manifest.get("text_encoder"), str(path))
    except TextEncoderError as err:
        fail(str(err).split(": ", 1)[-1], producer)
    if spec.dim != manifest["clip_dim"]:
        fail(f"text_encoder 'dim' {spec.dim} differs from clip_dim {manifest['clip_dim']}", producer)
    stages = manifest.get("stages")
    if not isinstance(stages, dict):
        fail("'stages' must be an object", producer)
    for stage in REQUIRED_STAGES:
        if stage not in stages:
            fail(f"required stage '{stage}' is missing", producer)
    for stage, entry in stages.items():
        if stage not in STAGES:
            fail(f"unknown stage '{stage}'", producer)
        if not isinstance(entry, dict) or not isinstance(entry.get("config_hash"), str):
            fail(f"stage '{stage}' needs a 'config' and a 'config_hash'", producer)
    if "pyramid" in stages:
        scales = stages["pyramid"].get("scales")
        if (
            not isinstance(scales, list)
            or not all(isinstance(s, (int, float)) for s in scales)
            or not _valid_pyramid_scales(scales)
        ):
            fail("pyramid 'scales' must be a non-empty increasing list in (0, 1]", producer)
    views = manifest.get("views")
    if not isinstance(views, dict):
        fail("'views' must be an object", producer)
    for stem, entry in views.items():
        if not isinstance(entry, dict) or not all(
            isinstance(entry.get(k), int) and entry[k] >= (0 if k == "num_masks" else 1)
            for k in ("height", "width", "num_masks")
        ):
            fail(f"view '{stem}' needs integer 'height', 'width', 'num_masks'", producer)


def _read_stage_record(path: Path) -> Optional[Dict[str, Any]]:
    try:
        record = json.loads(path.read_text(encoding="utf8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None


# --------------------------------------------------------------------------------------------------------------
# Writer


class CacheWriter:
    """Writes a layout-v1 cache view by view; resumable.

    Construction declares the stages and their configs. A stage folder whose recorded config hash differs (or
    whose dependency's does) is stale: its files are deleted. Files of a matching stage are kept, so a rerun
    can skip them (`has_view`). The manifest is removed until `finalize` writes the new one, so a reader never
    sees a cache that is half old, half new.

    Args:
        scene_dir: scene folder; the cache goes to scene_dir/cache_dir_name.
        producer: who made the data ("preprocess", "oracle", ...).
        stage_configs: stage name -> JSON-serialisable config; "masks" and "clip" are required; "pyramid"'s
            config must hold "scales" (increasing tile sides as fractions of the image height).
        synthetic: whether the semantics come from ground truth rather than foundation models.
        text_encoder: the text encoder that matches the clip/pyramid embeddings (its dim is D).
        dino_dim: Dd of the dino features.
        cache_dir_name: folder name inside the scene.
        extra: producer information stored under "producer_info" in the manifest.
        overwrite: replace a cache this writer would otherwise refuse to touch (another producer's, a finished
            one of other settings or other images); the old producer's files are all removed.
        scene_images: view stem -> image file; recorded in the manifest so that a cache copied to another scene
            (or kept after the images changed) is refused by readers (`SemanticCache.check_scene`).
    """

    def __init__(
        self,
        scene_dir: Union[str, Path],
        producer: str,
        stage_configs: Mapping[str, Mapping[str, Any]],
        text_encoder: TextEncoderSpec,
        synthetic: bool = False,
        dino_dim: int = 16,
        cache_dir_name: str = DEFAULT_CACHE_DIR_NAME,
        extra: Optional[Mapping[str, Any]] = None,
        overwrite: bool = False,
        scene_images: Optional[Mapping[str, Path]] = None,
    ):
        self.scene_dir = Path(scene_dir)
        self.root = self.scene_dir / cache_dir_name
        self.producer = producer
        self.synthetic = bool(synthetic)
        self.text_encoder = text_encoder
        self.clip_dim = int(text_encoder.dim)
        self.dino_dim = int(dino_dim)
        self.extra = dict(extra or {})
        if self.clip_dim <= 0 or self.dino_dim <= 0:
            raise CacheError(f"clip_dim and dino_dim must be positive, got {self.clip_dim}, {dino_dim}")
        for stage in stage_configs:
            if stage not in STAGES:
                raise CacheError(f"unknown cache stage '{stage}'; stages are {', '.join(STAGES)}")
        for stage in REQUIRED_STAGES:
            if stage not in stage_configs:
                raise CacheError(f"stage '{stage}' is required; pass its config in stage_configs")
        self.stage_configs = {s: dict(stage_configs[s]) for s in STAGES if s in stage_configs}
        self.pyramid_scales: Optional[Tuple[float, ...]] = None
        if "pyramid" in self.stage_configs:
            scales = [float(s) for s in self.stage_configs["pyramid"].get("scales", [])]
            if not _valid_pyramid_scales(scales):
                raise CacheError(f"pyramid config needs 'scales': an increasing list in (0, 1], got {scales}")
            self.pyramid_scales = tuple(scales)

        self.stage_hashes: Dict[str, str] = {}
        for stage, config in self.stage_configs.items():
            depends = {d: self.stage_hashes[d] for d in STAGE_DEPENDENCIES.get(stage, ()) if d in self.stage_hashes}
            # Each stage hashes only the width it stores, so a new DINO width does not rerun SAM.
            dims = (
                {"clip_dim": self.clip_dim}
                if stage in ("clip", "pyramid")
                else {"dino_dim": self.dino_dim}
                if stage == "dino"
                else {}
            )
            self.stage_hashes[stage] = config_hash({"stage": stage, **dims, **config}, depends)

        self.scene_record = scene_fingerprint(self.scene_dir, scene_images) if scene_images is not None else None
        manifest_path = self.root / MANIFEST_NAME
        self._previous_views: Dict[str, Any] = {}
        previous = self._guard_existing(overwrite)
        if manifest_path.is_file():
            if isinstance(previous.get("views"), dict):
                self._previous_views = previous["views"]
            manifest_path.unlink()
        self.root.mkdir(parents=True, exist_ok=True)
        self.reused: Dict[str, int] = {}
        for stage in self.stage_configs:
            self.reused[stage] = self._prepare_stage_dir(stage)

        self._mask_max: Dict[str, int] = {}
        self._view_extras: Dict[str, Dict[str, Any]] = {}

    def _guard_existing(self, overwrite: bool) -> Dict[str, Any]:
        """Never destroy another producer's data: refuse (without `overwrite`) a cache folder written by another
        producer, or a finished cache whose stages these settings would discard or that was built for other images;
        with `overwrite`, remove every file of the old cache that the new one does not keep. Returns the old
        manifest ({} when none is readable)."""
        root = self.root
        if not root.exists():
            return {}
        if not root.is_dir():
            raise CacheError(f"{root}: is a file, not a cache folder; move it away or choose another --cache-dir-name")
        entries = [p for p in root.iterdir() if not p.name.startswith(".")]
        foreign = [p.name for p in entries if p.name != MANIFEST_NAME and p.name not in STAGES]
        if foreign:
            raise CacheError(
                f"{root}: holds files that are not a semantic cache (e.g. '{foreign[0]}'); choose another "
                f"--cache-dir-name (nothing was changed)"
            )
        manifest_path = root / MANIFEST_NAME
        previous = _read_stage_record(manifest_path) if manifest_path.is_file() else None
        finished = isinstance(previous, dict)
        records = {stage: _read_stage_record(root / stage / STAGE_RECORD_NAME) for stage in STAGES}
        old_producer = previous.get("producer") if finished else None
        if old_producer is None:
            old_producer = next((r["producer"] for r in records.values() if r and isinstance(r.get("producer"), str)),
                                None)  # fmt: skip
        problem = None
        replace_all = False
        if old_producer is not None and old_producer != self.producer:
            state = "a finished cache" if finished else "an unfinished cache"
            problem = f"holds {state} of {producer_description(old_producer)}"
            replace_all = True
        elif finished:
            old_scene = previous.get("scene")
            if isinstance(old_scene, dict) and self.scene_record is not None and old_scene != self.scene_record:
                problem = "holds a finished cache built for other images (another scene, or the images changed)"
                replace_all = True
            else:
                discarded = [
                    stage for stage, record in records.items()
                    if record is not None and (stage not in self.stage_hashes
                                               or record.get("config_hash") != self.stage_hashes[stage])
                ]  # fmt: skip
                if discarded:
                    problem = (f"holds a finished cache of other settings (these settings would discard its "
                               f"{', '.join(discarded)} files)")  # fmt: skip
        if problem is not None and not overwrite:
            raise CacheError(
                f"{root}: {problem}; pass --overwrite to replace it, or --cache-dir-name NAME to write a new cache "
                f"beside it (nothing was changed)"
            )
        if overwrite and replace_all:
            for entry in entries:
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        elif overwrite:
            for stage in STAGES:  # stages these settings no longer write are stale
                if stage not in self.stage_configs and (root / stage).is_dir():
                    shutil.rmtree(root / stage)
        return previous if finished else {}

    def _prepare_stage_dir(self, stage: str) -> int:
        """Delete stale files of a stage and record its config; return how many finished views are kept."""
        stage_dir = self.root / stage
        stage_dir.mkdir(parents=True, exist_ok=True)
        record_path = stage_dir / STAGE_RECORD_NAME
        record = _read_stage_record(record_path)
        for tmp in stage_dir.glob(".*.tmp"):
            tmp.unlink()
        if record is None or record.get("config_hash") != self.stage_hashes[stage]:
            for path in stage_dir.glob("*.npy"):
                path.unlink()
            record = {
                "stage": stage,
                "producer": self.producer,
                "config": self.stage_configs[stage],
                "config_hash": self.stage_hashes[stage],
            }
            atomic_write_text(record_path, json.dumps(record, indent=2, sort_keys=True, default=_json_default))
        return sum(1 for _ in stage_dir.glob("*.npy"))

    def has_view(self, stage: str, stem: str) -> bool:
        """Whether `stage` of view `stem` is already written with the current config (resume)."""
        self._check_stage(stage)
        return (self.root / stage / f"{check_stem(stem)}.npy").is_file()

    def write_view(self, stage: str, stem: str, array: np.ndarray, **view_extras: Any) -> Path:
        """Validate and atomically write one stage file of one view.

        Args:
            stage: "masks" (int [H, W], -1 = none), "clip" (float [K, D] unit rows), "pyramid" (float
                [S, gh, gw, D], unit or all-zero rows), "dino" (float [h, w, Dd]).
            stem: view key (image file name without extension).
            array: the data; masks are stored as int16 when ids fit, else int32; features as float16.
            view_extras: JSON-serialisable extras for the manifest's entry of this view (e.g. instance_ids).

        Returns:
            The written path.
        """
        self._check_stage(stage)
        check_stem(stem)
        path = self.root / stage / f"{stem}.npy"
        array = np.asarray(array)
        where = f"write_view('{stage}', '{stem}')"
        if stage == "masks":
            if array.ndim != 2 or not np.issubdtype(array.dtype, np.integer) or 0 in array.shape:
                raise CacheError(
                    f"{where}: masks must be a non-empty integer [H, W] array, got {array.dtype} {list(array.shape)}"
                )
            low, high = (int(array.min()), int(array.max()))
            if low < -1:
                raise CacheError(f"{where}: mask ids must be >= -1 (-1 = no mask), got {low}")
            dtype = np.int16 if high < np.iinfo(np.int16).max else np.int32
            if high >= np.iinfo(np.int32).max:
                raise CacheError(f"{where}: mask id {high} does not fit int32")
            array = array.astype(dtype, copy=False)
            self._mask_max[stem] = high
        else:
            if not np.issubdtype(array.dtype, np.floating):
                raise CacheError(f"{where}: expected a floating array, got {array.dtype}")
            if not np.isfinite(array).all():
                raise CacheError(f"{where}: has non-finite values")
            expected_ndim = {"clip": 2, "pyramid": 4, "dino": 3}[stage]
            last = self.dino_dim if stage == "dino" else self.clip_dim
            if array.ndim != expected_ndim or array.shape[-1] != last:
                raise CacheError(
                    f"{where}: expected {expected_ndim} dims with last dim {last}, got {list(array.shape)}"
                )
            if stage == "pyramid" and array.shape[0] != len(self.pyramid_scales or ()):
                raise CacheError(
                    f"{where}: {array.shape[0]} scales, the pyramid config has {len(self.pyramid_scales or ())}"
                )
            if stage != "clip" and 0 in array.shape:
                raise CacheError(f"{where}: has an empty dimension {list(array.shape)}")
            if stage in ("clip", "pyramid"):
                norms = np.linalg.norm(array.astype(np.float32), axis=-1)
                bad = np.abs(norms - 1.0) > _UNIT_NORM_TOLERANCE
                if stage == "pyramid":
                    bad &= norms > 0  # all-zero tile = no embedding there
                if bad.any():
                    raise CacheError(
                        f"{where}: embeddings must be unit-normalised (found norm {float(norms[bad].flat[0]):.4f})"
                    )
            array = array.astype(FEATURE_DTYPE)
        if view_extras:
            self._view_extras.setdefault(stem, {}).update(json.loads(json.dumps(view_extras, default=_json_default)))
        atomic_save_npy(path, array)
        return path

    def finalize(self, expected_stems: Optional[Iterable[str]] = None) -> SemanticCache:
        """Check that every view has every declared stage with consistent shapes; write the manifest atomically.

        Args:
            expected_stems: views that must be present (e.g. every image of the scene); default: those written.

        Returns:
            The finished cache, opened for reading.
        """
        stems = sorted(p.stem for p in (self.root / "masks").glob("*.npy"))
        for stage in self.stage_configs:
            have = {p.stem for p in (self.root / stage).glob("*.npy")}
            for stem in stems:
                if stem not in have:
                    raise CacheError(
                        f"{self.root / stage / (stem + '.npy')}: view '{stem}' has masks but no {stage} "
                        f"file; write it before finalize()"
                    )
            for stem in sorted(have - set(stems)):
                raise CacheError(f"{self.root / stage / (stem + '.npy')}: view '{stem}' has {stage} but no masks")
        if expected_stems is not None:
            missing = sorted(set(expected_stems) - set(stems))
            if missing:
                raise CacheError(f"{self.root}: {len(missing)} view(s) not written, e.g. '{missing[0]}'")
        if not stems:
            raise CacheError(f"{self.root}: no views written")

        views: Dict[str, Dict[str, Any]] = {}
        for stem in stems:
            headers = {stage: read_npy_header(self.root / stage / f"{stem}.npy") for stage in self.stage_configs}
            masks_header, clip_header = headers["masks"], headers["clip"]
            entry = {"height": masks_header.shape[0], "width": masks_header.shape[1], "num_masks": clip_header.shape[0]}
            # Extras of a view kept from an earlier run (its masks not rewritten now) come from the old manifest.
            kept = stem not in self._view_extras and stem not in self._mask_max
            previous = self._previous_views.get(stem) if kept else None
            extras = self._view_extras.get(stem) or (
                {k: v for k, v in previous.items() if k not in entry} if isinstance(previous, dict) else {}
            )
            entry.update({k: v for k, v in extras.items() if k not in entry})
            for stage, header in headers.items():
                shape, dtypes = expected_stage_layout(stage, entry, self.clip_dim, self.dino_dim, self.pyramid_scales)
                problem = _layout_problem(header, shape, dtypes)
                if problem:
                    raise CacheError(f"{self.root / stage / (stem + '.npy')}: {stage} of view '{stem}' {problem}")
            mask_max = self._mask_max.get(stem)
            if mask_max is None:  # written by an earlier run: check the ids once
                mask_max = int(np.max(memmap_npy(self.root / "masks" / f"{stem}.npy", masks_header)))
            if mask_max >= entry["num_masks"]:
                raise CacheError(
                    f"{self.root / 'masks' / (stem + '.npy')}: mask id {mask_max} but clip/{stem}.npy "
                    f"has only {entry['num_masks']} rows"
                )
            views[stem] = entry

        stages: Dict[str, Dict[str, Any]] = {}
        for stage, config in self.stage_configs.items():
            stages[stage] = {"config": config, "config_hash": self.stage_hashes[stage]}
            if stage == "pyramid":
                stages[stage]["scales"] = list(self.pyramid_scales or ())
        manifest = {
            "format": CACHE_FORMAT,
            "version": CACHE_VERSION,
            "producer": self.producer,
            "synthetic": self.synthetic,
            "clip_dim": self.clip_dim,
            "dino_dim": self.dino_dim,
            "text_encoder": self.text_encoder.to_json(),
            "stages": stages,
            "views": views,
        }
        if self.scene_record is not None:
            manifest["scene"] = self.scene_record
        if self.extra:
            manifest["producer_info"] = self.extra
        atomic_write_text(
            self.root / MANIFEST_NAME, json.dumps(manifest, indent=1, sort_keys=False, default=_json_default) + "\n"
        )
        return SemanticCache.open(self.scene_dir, self.root.name)

    def _check_stage(self, stage: str) -> None:
        if stage not in self.stage_configs:
            raise CacheError(
                f"stage '{stage}' was not declared in stage_configs (declared: {', '.join(self.stage_configs)})"
            )
