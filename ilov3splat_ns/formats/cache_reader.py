"""Reader of the semantic cache: `SemanticCache.open` reads and checks the manifest only; `view` memory-maps one
view's files after checking their headers against it (layout: `cache_layout.py`, docs/cache_layout.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec
from ilov3splat_ns.formats.cache_layout import (
    CACHE_FORMAT,
    CACHE_VERSION,
    DEFAULT_CACHE_DIR_NAME,
    MANIFEST_NAME,
    REQUIRED_STAGES,
    STAGE_RECORD_NAME,
    STAGES,
    CacheError,
    CacheNotFoundError,
    build_command,
    expected_stage_layout,
    image_fingerprint,
    layout_problem,
    read_stage_record,
    valid_pyramid_scales,
)
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.formats.npy import NpyHeader, all_finite, memmap_npy, read_npy_header


class SemanticCache:
    """Reader of a version-2 cache (`CACHE_VERSION`). Opening reads the manifest only; `view` memory-maps one view's files."""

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
        validate_manifest(manifest, path, scene_dir)
        cache = cls(root, manifest, scene_dir)
        cache._check_stage_records()
        return cache

    def _check_stage_records(self) -> None:
        """Every stage folder must still hold the files the manifest describes (not a later, unfinished run's)."""
        for stage, entry in self.stages.items():
            record_path = self.root / stage / STAGE_RECORD_NAME
            record = read_stage_record(record_path)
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
        problem = layout_problem(header, *expected)
        if problem:
            raise CacheError(f"{path}: {stage} of view '{stem}' {problem}; {fix}")
        if header.dtype.kind == "f" and not all_finite(memmap_npy(path, header)):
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


def validate_manifest(manifest: Any, path: Path, scene_dir: Path) -> None:
    """Refuse a manifest that is not a readable version-2 cache's, in one line naming `path` and the rebuild."""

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
            or not valid_pyramid_scales(scales)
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
