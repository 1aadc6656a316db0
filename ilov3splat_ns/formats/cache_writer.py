"""Writer of the semantic cache, the one way both producers (`ilov3splat-preprocess`, `ilov3splat-oracle-cache`)
write it: `open_cache_writer` checks room and permissions up front, compares the settings of `--shard` jobs, and
returns a `CacheWriter` that writes each (view, stage) file atomically and the manifest last (layout:
`cache_layout.py`, docs/cache_layout.md).
"""

from __future__ import annotations

import contextlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderSpec
from ilov3splat_ns.formats.cache_layout import (
    CACHE_FORMAT,
    CACHE_VERSION,
    DEFAULT_CACHE_DIR_NAME,
    FEATURE_DTYPE,
    MANIFEST_NAME,
    REQUIRED_STAGES,
    SHARDS_DIR_NAME,
    STAGE_DEPENDENCIES,
    STAGE_RECORD_NAME,
    STAGES,
    CacheError,
    check_stem,
    config_hash,
    expected_stage_layout,
    grid_shape,
    json_default,
    layout_problem,
    producer_description,
    read_stage_record,
    scene_fingerprint,
    valid_pyramid_scales,
)
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.npy import atomic_save_npy, memmap_npy, read_npy_header
from ilov3splat_ns.utils.cli import os_error_message
from ilov3splat_ns.utils.io import atomic_write_text, check_output_dir

_UNIT_NORM_TOLERANCE = 1e-2  # float16 rounding of a unit 512-d vector moves its norm by ~1e-4
CACHE_ELSEWHERE = "a copy of the scene on a writable disk with room, passed as --data"
"""Where a producer can write a cache its scene folder cannot take (the cache always lives inside the scene)."""


class CacheWriteError(CacheError, OSError):
    """The file system refused a cache write (read-only, full, no permission); the message names the path."""


@contextlib.contextmanager
def _cache_os_errors() -> Iterator[None]:
    """An OSError while writing the cache becomes one line that names the path and a fix these commands have."""
    try:
        yield
    except CacheError:
        raise
    except OSError as err:
        if err.errno is None:
            raise
        raise CacheWriteError(os_error_message(err, elsewhere=CACHE_ELSEWHERE)) from None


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


def stage_hashes(stage_configs: Mapping[str, Mapping[str, Any]], clip_dim: int, dino_dim: int) -> Dict[str, str]:
    """Stage -> hash of its config, of the width it stores and of the hashes of the stages it indexes."""
    hashes: Dict[str, str] = {}
    for stage in STAGES:
        if stage not in stage_configs:
            continue
        depends = {d: hashes[d] for d in STAGE_DEPENDENCIES.get(stage, ()) if d in hashes}
        # Each stage hashes only the width it stores, so a new DINO width does not rerun SAM.
        dims = (
            {"clip_dim": clip_dim}
            if stage in ("clip", "pyramid")
            else {"dino_dim": dino_dim}
            if stage == "dino"
            else {}
        )
        hashes[stage] = config_hash({"stage": stage, **dims, **stage_configs[stage]}, depends)
    return hashes


# --------------------------------------------------------------------------------------------------------------
# --shard jobs: the settings of each, compared before anything is deleted


@dataclass(frozen=True)
class ShardJob:
    """One job of a producer run split over views (`--shard i/n`), or the run that finalizes the shards."""

    label: str
    """How the job is named in messages: "--shard 1/4", "--finalize-only" or the command of a whole run."""
    index: Optional[int] = None
    """i of --shard i/n; None for a run that is not a shard (a whole run or a finalize)."""
    count: Optional[int] = None
    """n of --shard i/n."""
    settings: Mapping[str, Any] = field(default_factory=dict)
    """Flag -> value the job runs with (JSON-serialisable): recorded per shard, and named when shards differ."""

    @property
    def name(self) -> Optional[str]:
        """ "i/n", None when the job is not a shard."""
        return None if self.index is None else f"{self.index}/{self.count}"


def shard_record_path(root: Path, index: int, count: int) -> Path:
    return Path(root) / SHARDS_DIR_NAME / f"{index}-of-{count}.json"


def _shard_records(root: Path) -> List[Tuple[Path, Dict[str, Any]]]:
    """(path, record) of the readable shard records of a cache folder, in file-name order."""
    folder = Path(root) / SHARDS_DIR_NAME
    paths = sorted(folder.glob("*.json")) if folder.is_dir() else []
    records = [(path, read_stage_record(path)) for path in paths]
    return [(path, r) for path, r in records if r is not None and isinstance(r.get("shard"), str)]


def _setting_differences(theirs: Mapping[str, Any], mine: Mapping[str, Any]) -> List[str]:
    """ "--flag THEIRS there, MINE here" for each setting that differs."""
    differences = []
    for flag in sorted(set(theirs) | set(mine)):
        if theirs.get(flag) != mine.get(flag):
            differences.append(f"{flag} {theirs.get(flag)} there, {mine.get(flag)} here")
    return differences


def check_shard_settings(root: Path, hashes: Mapping[str, str], job: ShardJob) -> None:
    """Refuse a job whose settings differ from those another --shard job of this cache recorded: its stale-file
    rule would delete that shard's finished files. Reads only; raises CacheError naming the shard and setting."""
    mine = json.loads(json.dumps(dict(job.settings), default=json_default))
    differing = [r for _, r in _shard_records(root) if r["shard"] != job.name and r.get("stage_hashes") != dict(hashes)]
    if not differing:
        return
    names = ", ".join(r["shard"] for r in differing)
    settings = _setting_differences(differing[0].get("settings") or {}, mine)
    what = "; ".join(settings[:3]) if settings else "their stage settings differ"
    plural = "s" if len(differing) > 1 else ""
    raise CacheError(
        f"{job.label}: shard{plural} {names} of {root} ran with other settings ({what}); run every shard and the "
        f"finalize with the same settings, or pass --overwrite to discard {'their' if plural else 'its'} files "
        f"(nothing was changed)"
    )


# --------------------------------------------------------------------------------------------------------------
# The entry both producers use


def open_cache_writer(
    scene_dir: Union[str, Path],
    producer: str,
    stage_configs: Mapping[str, Mapping[str, Any]],
    text_encoder: TextEncoderSpec,
    *,
    view_sizes: Sequence[Tuple[int, int]],
    synthetic: bool = False,
    dino_dim: int = 16,
    dino_long_side: int = 64,
    masks_per_view: int = 64,
    cache_dir_name: str = DEFAULT_CACHE_DIR_NAME,
    extra: Optional[Mapping[str, Any]] = None,
    overwrite: bool = False,
    scene_images: Optional[Mapping[str, Path]] = None,
    job: Optional[ShardJob] = None,
) -> "CacheWriter":
    """Start (or resume) writing the cache of `scene_dir`: before anything is computed or deleted, the cache folder
    must be writable with room for the whole cache (sized from `view_sizes` and the stage configs), and a --shard
    job's settings must match those of the other shards; then the `CacheWriter`.

    Args:
        view_sizes: (H, W) of every view as the cache stores it, for the free-space check.
        dino_long_side: cells of a DINO map along the longer side (an estimate where the producer's grid differs).
        masks_per_view: an estimate of K, for the free-space check.
        job: the shard this run is (its settings are recorded and compared), or None for a plain library call.
        Others: as `CacheWriter`.
    """
    pyramid = stage_configs.get("pyramid") or {}
    expected = expected_cache_bytes(
        view_sizes,
        int(text_encoder.dim),
        dino_dim,
        len(pyramid.get("scales", ())),
        int(pyramid.get("grid_long_side", 32)),
        dino_long_side if "dino" in stage_configs else 0,
        masks_per_view=masks_per_view,
    )
    with _cache_os_errors():
        check_output_dir(Path(scene_dir) / cache_dir_name, expected, create=False)
    return CacheWriter(
        scene_dir,
        producer,
        stage_configs,
        text_encoder,
        synthetic=synthetic,
        dino_dim=dino_dim,
        cache_dir_name=cache_dir_name,
        extra=extra,
        overwrite=overwrite,
        scene_images=scene_images,
        job=job,
    )


# --------------------------------------------------------------------------------------------------------------
# The writer


class CacheWriter:
    """Writes a version-2 cache (`CACHE_VERSION`) view by view; resumable.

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
        job: the --shard job (or finalize run) this writer serves: its settings are compared with those the other
            shards recorded before any file is deleted (`check_shard_settings`), and a shard records its own.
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
        job: Optional[ShardJob] = None,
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
            if not valid_pyramid_scales(scales):
                raise CacheError(f"pyramid config needs 'scales': an increasing list in (0, 1], got {scales}")
            self.pyramid_scales = tuple(scales)

        self.stage_hashes: Dict[str, str] = stage_hashes(self.stage_configs, self.clip_dim, self.dino_dim)
        self.job = job

        self.scene_record = scene_fingerprint(self.scene_dir, scene_images) if scene_images is not None else None
        manifest_path = self.root / MANIFEST_NAME
        self._previous_views: Dict[str, Any] = {}
        if job is not None and not overwrite:  # before anything is deleted: another shard's files are not stale
            check_shard_settings(self.root, self.stage_hashes, job)
        with _cache_os_errors():
            previous = self._guard_existing(overwrite)
            if manifest_path.is_file():
                if isinstance(previous.get("views"), dict):
                    self._previous_views = previous["views"]
                manifest_path.unlink()
            self.root.mkdir(parents=True, exist_ok=True)
            self._record_shard(overwrite)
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
        foreign = [p.name for p in entries if p.name not in (MANIFEST_NAME, SHARDS_DIR_NAME, *STAGES)]
        if foreign:
            raise CacheError(
                f"{root}: holds files that are not a semantic cache (e.g. '{foreign[0]}'); choose another "
                f"--cache-dir-name (nothing was changed)"
            )
        manifest_path = root / MANIFEST_NAME
        previous = read_stage_record(manifest_path) if manifest_path.is_file() else None
        finished = isinstance(previous, dict)
        records = {stage: read_stage_record(root / stage / STAGE_RECORD_NAME) for stage in STAGES}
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

    def _record_shard(self, overwrite: bool) -> None:
        """A shard records the settings it runs with; with --overwrite, records of other settings go (their
        files are now stale and deleted as such)."""
        if self.job is None:
            return
        if overwrite:
            for path, record in _shard_records(self.root):
                if record.get("stage_hashes") != self.stage_hashes:
                    path.unlink()
        if self.job.index is None:
            return
        record = {"shard": self.job.name, "stage_hashes": self.stage_hashes, "settings": dict(self.job.settings)}
        path = shard_record_path(self.root, self.job.index, self.job.count)
        path.parent.mkdir(exist_ok=True)
        atomic_write_text(path, json.dumps(record, indent=2, sort_keys=True, default=json_default) + "\n")

    def _prepare_stage_dir(self, stage: str) -> int:
        """Delete stale files of a stage and record its config; return how many finished views are kept."""
        stage_dir = self.root / stage
        stage_dir.mkdir(parents=True, exist_ok=True)
        record_path = stage_dir / STAGE_RECORD_NAME
        record = read_stage_record(record_path)
        if self.job is None or self.job.index is None:  # a parallel shard may be writing its temporary files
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
            atomic_write_text(record_path, json.dumps(record, indent=2, sort_keys=True, default=json_default))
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
            self._view_extras.setdefault(stem, {}).update(json.loads(json.dumps(view_extras, default=json_default)))
        with _cache_os_errors():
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
                problem = layout_problem(header, shape, dtypes)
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
        with _cache_os_errors():
            atomic_write_text(
                self.root / MANIFEST_NAME, json.dumps(manifest, indent=1, sort_keys=False, default=json_default) + "\n"
            )
            # The shards are done: their settings are the manifest's now.
            if (self.root / SHARDS_DIR_NAME).is_dir():
                shutil.rmtree(self.root / SHARDS_DIR_NAME)
        return SemanticCache.open(self.scene_dir, self.root.name)

    def _check_stage(self, stage: str) -> None:
        if stage not in self.stage_configs:
            raise CacheError(
                f"stage '{stage}' was not declared in stage_configs (declared: {', '.join(self.stage_configs)})"
            )
