"""The object map on disk: a folder a robot can load without the model (docs/object_map.md, field by field).

    MAP/manifest.json      format, version, text encoder, the run it came from, frame, relevancy and selection
                           settings, vocabulary, counts (written last: a folder with a manifest is complete)
    MAP/objects.json       per object: id, Gaussian count, centroid, axis-aligned and oriented boxes, opacity
                           masses, CLIP scale, top vocabulary labels with scores, its PLY
    MAP/objects.npz        ids [K] int32, embeddings [K, D] float16 (unit), gaussian_labels [N] int32 (-1 noise)
    MAP/scene.ply          every Gaussian (standard 3DGS PLY, world frame); vertex i has gaussian_labels[i]
    MAP/objects/<id>.ply   one object's Gaussians

Plain JSON and a pickle-free .npz: reading needs numpy and the text-encoder spec only (no torch model, no
nerfstudio). Everything geometric is in the world frame of the input data (transforms.json), with the dataparser
transform undone and recorded in the manifest.
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_write_bytes, atomic_write_text

MAP_FORMAT = "ilov3splat-object-map"
MAP_VERSION = 1
MANIFEST_NAME = "manifest.json"
OBJECTS_JSON = "objects.json"
ARRAYS_NPZ = "objects.npz"
SCENE_PLY = "scene.ply"
OBJECT_PLY_DIR = "objects"
EXPORT_COMMAND = "ilov3splat-export-map"


class ObjectMapError(Ilov3SplatError):
    """An object map folder is missing, incomplete or malformed; the message names the file and the fix."""


@dataclass
class MapObject:
    """One object (instance) of the map. Positions in the world frame of the input data."""

    id: int
    """Instance id of the run's clustering (row of objects.npz `ids`, value in `gaussian_labels`)."""
    num_gaussians: int
    """Gaussians of the object."""
    centroid: np.ndarray
    """[3] mean of its Gaussians' centres."""
    aabb_min: np.ndarray
    """[3] axis-aligned box, lower corner (over the Gaussians' centres)."""
    aabb_max: np.ndarray
    """[3] axis-aligned box, upper corner."""
    obb_center: np.ndarray
    """[3] oriented box centre."""
    obb_axes: np.ndarray
    """[3, 3] rows: the box's unit axes (principal axes of the centres, largest spread first, right-handed)."""
    obb_half_extents: np.ndarray
    """[3] half side lengths along obb_axes."""
    opacity_mass: float
    """Sum of its Gaussians' opacities."""
    visible_opacity_mass: float
    """Its composited opacity over the views (sum over pixels of T·alpha of its Gaussians) divided by the views'
    pixel count: the mean fraction of a view it covers after occlusion. Floaters and hidden clusters are near 0."""
    clip_scale: float
    """Tile scale its embedding was decoded at (where its Gaussians' embeddings agree most)."""
    embedding_agreement: float
    """Norm of the mean of its Gaussians' unit embeddings at clip_scale (1: all identical)."""
    semantic_cluster: int
    """Stage-1 (HDBSCAN) cluster it was split from."""
    labels: List[Tuple[str, float]]
    """Top vocabulary labels with their LERF relevancy, best first."""
    ply: str = ""
    """Its PLY, relative to the map folder ("" when not exported)."""

    def to_json(self) -> Dict[str, Any]:
        def vec(v: np.ndarray) -> List[float]:
            return [round(float(x), 6) for x in np.asarray(v).reshape(-1)]

        return {
            "id": self.id,
            "num_gaussians": self.num_gaussians,
            "centroid": vec(self.centroid),
            "aabb": {"min": vec(self.aabb_min), "max": vec(self.aabb_max)},
            "obb": {
                "center": vec(self.obb_center),
                "axes": [vec(a) for a in self.obb_axes],
                "half_extents": vec(self.obb_half_extents),
            },  # fmt: skip
            "opacity_mass": round(float(self.opacity_mass), 6),
            "visible_opacity_mass": round(float(self.visible_opacity_mass), 8),
            "clip_scale": round(float(self.clip_scale), 6),
            "embedding_agreement": round(float(self.embedding_agreement), 6),
            "semantic_cluster": self.semantic_cluster,
            "labels": [{"label": label, "score": round(float(score), 6)} for label, score in self.labels],
            "ply": self.ply,
        }

    @classmethod
    def from_json(cls, data: Any, where: str) -> "MapObject":
        try:
            return cls(
                id=int(data["id"]), num_gaussians=int(data["num_gaussians"]),
                centroid=_vector(data["centroid"], (3,)), aabb_min=_vector(data["aabb"]["min"], (3,)),
                aabb_max=_vector(data["aabb"]["max"], (3,)), obb_center=_vector(data["obb"]["center"], (3,)),
                obb_axes=_vector(data["obb"]["axes"], (3, 3)),
                obb_half_extents=_vector(data["obb"]["half_extents"], (3,)),
                opacity_mass=float(data["opacity_mass"]), visible_opacity_mass=float(data["visible_opacity_mass"]),
                clip_scale=float(data["clip_scale"]), embedding_agreement=float(data["embedding_agreement"]),
                semantic_cluster=int(data["semantic_cluster"]),
                labels=[(str(item["label"]), float(item["score"])) for item in data["labels"]],
                ply=str(data.get("ply", "")),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as err:
            raise ObjectMapError(f"{where}: malformed object entry ({type(err).__name__}: {err}); re-export the map "
                                 f"with {EXPORT_COMMAND}") from None  # fmt: skip


def _vector(value: Any, shape: Tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape or not np.isfinite(array).all():
        raise ValueError(f"expected finite numbers of shape {shape}")
    return array


@dataclass
class MapManifest:
    """manifest.json: what the map is and where it came from."""

    text_encoder: TextEncoderSpec
    """The encoder whose space the embeddings live in (the run's cache recorded it); queries build it from this."""
    num_objects: int
    """K, rows of objects.npz and entries of objects.json."""
    num_gaussians: int
    """N, length of gaussian_labels and vertices of scene.ply."""
    source: Dict[str, Any] = field(default_factory=dict)
    """The run: config.yml, checkpoint (name, size, mtime), scene folder, method."""
    frame: Dict[str, Any] = field(default_factory=dict)
    """World frame of the input data, and the dataparser transform undone to get there."""
    relevancy: Dict[str, Any] = field(default_factory=dict)
    """canonical_negatives (phrases) and temperature of the LERF relevancy every score uses."""
    selection: Dict[str, Any] = field(default_factory=dict)
    """Default threshold, threshold_mode and min_score of a query (the full query's defaults)."""
    scales: List[float] = field(default_factory=list)
    """Tile scales swept for each object's clip_scale."""
    vocabulary: Dict[str, Any] = field(default_factory=dict)
    """source (instances.json, the packaged household list, or the user's file) and labels."""
    clustering: Dict[str, Any] = field(default_factory=dict)
    """The clustering settings the objects came from."""
    created_by: str = ""
    """Exporter and package version."""

    def to_json(self) -> Dict[str, Any]:
        return {
            "format": MAP_FORMAT,
            "version": MAP_VERSION,
            "created_by": self.created_by,
            "text_encoder": self.text_encoder.to_json(),
            "num_objects": self.num_objects,
            "num_gaussians": self.num_gaussians,
            "source": self.source,
            "frame": self.frame,
            "relevancy": self.relevancy,
            "selection": self.selection,
            "scales": [round(float(s), 6) for s in self.scales],
            "vocabulary": self.vocabulary,
            "clustering": self.clustering,
            "files": {
                "objects": OBJECTS_JSON,
                "arrays": ARRAYS_NPZ,
                "scene_ply": SCENE_PLY,
                "object_plys": f"{OBJECT_PLY_DIR}/<id>.ply",
            },  # fmt: skip
        }

    @classmethod
    def from_json(cls, data: Any, where: str) -> "MapManifest":
        if not isinstance(data, Mapping) or data.get("format") != MAP_FORMAT:
            raise ObjectMapError(f"{where}: not an object map manifest; export one with {EXPORT_COMMAND}")
        if data.get("version") != MAP_VERSION:
            raise ObjectMapError(f"{where}: object map version {data.get('version')!r}, this reader reads version "
                                 f"{MAP_VERSION}; re-export the map with {EXPORT_COMMAND}")  # fmt: skip
        try:
            spec = TextEncoderSpec.from_json(data.get("text_encoder"), where)
        except TextEncoderError as err:
            raise ObjectMapError(str(err)) from None
        relevancy = data.get("relevancy")
        if (not isinstance(relevancy, Mapping) or not isinstance(relevancy.get("canonical_negatives"), list)
                or not relevancy["canonical_negatives"] or not isinstance(relevancy.get("temperature"), (int, float))):  # fmt: skip
            raise ObjectMapError(f"{where}: 'relevancy' needs canonical_negatives (a non-empty list) and a "
                                 f"temperature; re-export the map with {EXPORT_COMMAND}")  # fmt: skip
        try:
            return cls(
                text_encoder=spec, num_objects=int(data["num_objects"]), num_gaussians=int(data["num_gaussians"]),
                source=dict(data.get("source") or {}), frame=dict(data.get("frame") or {}),
                relevancy=dict(relevancy), selection=dict(data.get("selection") or {}),
                scales=[float(s) for s in data.get("scales", [])], vocabulary=dict(data.get("vocabulary") or {}),
                clustering=dict(data.get("clustering") or {}), created_by=str(data.get("created_by", "")),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as err:
            raise ObjectMapError(f"{where}: malformed manifest ({type(err).__name__}: {err}); re-export the map "
                                 f"with {EXPORT_COMMAND}") from None  # fmt: skip


def write_object_map(
    folder: Path,
    manifest: MapManifest,
    objects: Sequence[MapObject],
    embeddings: np.ndarray,
    gaussian_labels: np.ndarray,
) -> None:
    """Write objects.json, objects.npz and, last, manifest.json (PLYs are the exporter's), atomically each.

    Args:
        folder: the map folder.
        manifest: its num_objects / num_gaussians must match the arrays.
        objects: K objects, in the order of the embedding rows.
        embeddings: [K, D] unit embeddings (stored float16).
        gaussian_labels: [N] object id per Gaussian, -1 = noise.
    """
    folder = Path(folder)
    embeddings = np.asarray(embeddings, dtype=np.float32)
    if embeddings.shape != (len(objects), manifest.text_encoder.dim) or manifest.num_objects != len(objects):
        raise ObjectMapError(f"{folder}: {len(objects)} objects, {manifest.num_objects} in the manifest and "
                             f"embeddings {embeddings.shape} of a {manifest.text_encoder.dim}-d encoder")  # fmt: skip
    gaussian_labels = np.asarray(gaussian_labels).astype(np.int32)
    if gaussian_labels.shape != (manifest.num_gaussians,):
        raise ObjectMapError(f"{folder}: {gaussian_labels.shape[0]} Gaussian labels for {manifest.num_gaussians}")
    (folder / MANIFEST_NAME).unlink(missing_ok=True)  # an interrupted re-export leaves no stale, complete-looking map
    document = {"format": MAP_FORMAT, "version": MAP_VERSION, "objects": [o.to_json() for o in objects]}
    atomic_write_text(folder / OBJECTS_JSON, json.dumps(document, indent=1) + "\n")
    buffer = io.BytesIO()
    np.savez(buffer, ids=np.array([o.id for o in objects], dtype=np.int32), embeddings=embeddings.astype(np.float16),
             gaussian_labels=gaussian_labels)  # fmt: skip
    atomic_write_bytes(folder / ARRAYS_NPZ, buffer.getvalue())
    atomic_write_text(folder / MANIFEST_NAME, json.dumps(manifest.to_json(), indent=2) + "\n")


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise ObjectMapError(f"{path}: not found; the map folder is incomplete, re-export it with {EXPORT_COMMAND}")
    try:
        return json.loads(path.read_text(encoding="utf8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ObjectMapError(f"{path}: not valid JSON ({err}); re-export the map with {EXPORT_COMMAND}") from None


def read_manifest(folder: Path) -> MapManifest:
    """The manifest of a map folder (validated)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ObjectMapError(f"--map {folder}: no such folder; export a map with {EXPORT_COMMAND} --load-config "
                             f"RUN/config.yml --output-dir {folder}")  # fmt: skip
    if not (folder / MANIFEST_NAME).is_file():
        raise ObjectMapError(f"{folder / MANIFEST_NAME}: not found; {folder} is not a (complete) object map, export "
                             f"one with {EXPORT_COMMAND}")  # fmt: skip
    return MapManifest.from_json(_read_json(folder / MANIFEST_NAME), str(folder / MANIFEST_NAME))


def read_objects(folder: Path, manifest: MapManifest) -> Tuple[List[MapObject], np.ndarray]:
    """objects.json and the embeddings [K, D] float32 (rows in the objects' order), checked against each other."""
    path = Path(folder) / OBJECTS_JSON
    document = _read_json(path)
    if not isinstance(document, Mapping) or not isinstance(document.get("objects"), list):
        raise ObjectMapError(f"{path}: needs an 'objects' list; re-export the map with {EXPORT_COMMAND}")
    objects = [MapObject.from_json(entry, str(path)) for entry in document["objects"]]
    arrays = _open_arrays(Path(folder))
    ids, embeddings = arrays["ids"], arrays["embeddings"]
    k, dim = manifest.num_objects, manifest.text_encoder.dim
    if len(objects) != k or ids.shape != (k,) or embeddings.shape != (k, dim):
        raise ObjectMapError(f"{Path(folder) / ARRAYS_NPZ}: ids {ids.shape} and embeddings {embeddings.shape} do "
                             f"not match {len(objects)} objects of a {dim}-d encoder ({k} in the manifest); "
                             f"re-export the map")  # fmt: skip
    if [o.id for o in objects] != ids.tolist():
        raise ObjectMapError(f"{path}: object ids differ from {ARRAYS_NPZ}'s; re-export the map")
    bad = np.flatnonzero(~np.isfinite(embeddings).all(axis=-1))
    if bad.size:  # a NaN row scores NaN against every text: every query would answer "no match"
        raise ObjectMapError(f"{Path(folder) / ARRAYS_NPZ}: non-finite embeddings of {bad.size} object(s) (ids "
                             f"{ids[bad[:5]].tolist()}); re-export the map with {EXPORT_COMMAND}")  # fmt: skip
    return objects, embeddings.astype(np.float32)


def read_gaussian_labels(folder: Path, manifest: MapManifest) -> np.ndarray:
    """[N] int32 object id per Gaussian (vertex of scene.ply), -1 = noise."""
    labels = _open_arrays(Path(folder), ("gaussian_labels",))["gaussian_labels"]
    if labels.shape != (manifest.num_gaussians,):
        raise ObjectMapError(f"{Path(folder) / ARRAYS_NPZ}: {labels.shape} Gaussian labels, the manifest says "
                             f"{manifest.num_gaussians}; re-export the map")  # fmt: skip
    if labels.size and (labels.min() < -1 or labels.max() >= manifest.num_objects):
        raise ObjectMapError(f"{Path(folder) / ARRAYS_NPZ}: Gaussian labels outside -1..{manifest.num_objects - 1}; "
                             f"re-export the map with {EXPORT_COMMAND}")  # fmt: skip
    return labels


def _open_arrays(folder: Path, names: Sequence[str] = ("ids", "embeddings")) -> Dict[str, np.ndarray]:
    path = folder / ARRAYS_NPZ
    if not path.is_file():
        raise ObjectMapError(f"{path}: not found; the map folder is incomplete, re-export it with {EXPORT_COMMAND}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: np.array(data[name]) for name in names}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        # a truncated or partly overwritten file: a bad zip directory, a bad member CRC or a short read
        raise ObjectMapError(f"{path}: unreadable ({type(err).__name__}: {err}); re-export the map with "
                             f"{EXPORT_COMMAND}") from None  # fmt: skip


def read_vocabulary(path: Path) -> List[str]:
    """Labels of a vocabulary file: one per line, blank lines and lines starting with # skipped, duplicates once."""
    path = Path(path)
    if not path.is_file():
        raise ObjectMapError(f"--vocabulary {path}: no such file; pass a text file with one label per line")
    lines = [line.strip() for line in path.read_text(encoding="utf8").splitlines()]
    labels = list(dict.fromkeys(line for line in lines if line and not line.startswith("#")))
    if not labels:
        raise ObjectMapError(f"--vocabulary {path}: no labels; write one label per line")
    return labels


def default_vocabulary_path() -> Path:
    """The packaged household vocabulary (replace it with --vocabulary FILE)."""
    return Path(__file__).with_name("household_vocabulary.txt")
