"""ScanNet's 3D instance annotations of a scene, as labelled points (the class-agnostic protocol's ground truth).

A ScanNet scene folder after the usual `.sens` export (`color/`, `depth/`, `pose/`, `intrinsic/`, read by
nerfstudio's `scannet-data` dataparser) plus the annotation files ScanNet ships with it:

    <scene>_vh_clean_2.ply                 mesh; its vertices are the GT points (world frame of pose/*.txt)
    <scene>_vh_clean_2.0.010000.segs.json  {"segIndices": [segment id of each vertex]}
    <scene>.aggregation.json               {"segGroups": [{"objectId", "label", "segments": [...]}, ...]}

Each vertex takes instance id objectId + 1 from the segGroup holding its segment. Vertices of an excluded class
(`exclude_classes`, default wall / floor / ceiling, case-insensitive) get id 0: background, which is not a GT
instance but stays in the evaluated set (a prediction spilling onto the floor is penalised). Vertices no group
covers (unannotated) get -1 and are ignored. This matches `evaluation.metrics.instance_segmentation_scores`.
No nerfstudio and no producer is imported here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_open, atomic_write_text

SCANNET_EXCLUDED_CLASSES: Tuple[str, ...] = ("wall", "floor", "ceiling")
"""Classes that are background for the class-agnostic protocol (structure, not objects)."""
UNANNOTATED_ID = -1
BACKGROUND_ID = 0


class ScanNetError(Ilov3SplatError):
    """ScanNet annotation files are missing or malformed; the message names the file."""


@dataclass(frozen=True)
class ScanNetPaths:
    """The three annotation files of a scene."""

    mesh: Path
    segments: Path
    aggregation: Path


@dataclass
class ScanNetAnnotations:
    """Labelled mesh vertices of one scene."""

    points: np.ndarray
    """[N, 3] float32 vertices in the scene's world frame (the frame of pose/*.txt)."""
    colors: np.ndarray
    """[N, 3] uint8 vertex colours."""
    instance: np.ndarray
    """[N] int32: objectId + 1, 0 = excluded class (background), -1 = unannotated."""
    labels: Dict[int, str] = field(default_factory=dict)
    """Instance id -> class label, for the instances kept (excluded ones are not listed)."""
    excluded: Tuple[str, ...] = SCANNET_EXCLUDED_CLASSES
    """The classes mapped to background."""


def scene_name_of(scene_dir: Path) -> str:
    """ScanNet's scene id: the folder name (e.g. scene0000_00), or the stem of the one *_vh_clean_2.ply inside."""
    scene_dir = Path(scene_dir)
    if (scene_dir / f"{scene_dir.name}_vh_clean_2.ply").is_file():
        return scene_dir.name
    meshes = sorted(scene_dir.glob("*_vh_clean_2.ply"))
    return meshes[0].name[: -len("_vh_clean_2.ply")] if len(meshes) == 1 else scene_dir.name


def annotation_paths(scene_dir: Path, scene_name: Optional[str] = None) -> ScanNetPaths:
    """Where the annotation files of a scene are (they need not exist)."""
    scene_dir = Path(scene_dir)
    name = scene_name or scene_name_of(scene_dir)
    return ScanNetPaths(scene_dir / f"{name}_vh_clean_2.ply", scene_dir / f"{name}_vh_clean_2.0.010000.segs.json",
                        scene_dir / f"{name}.aggregation.json")  # fmt: skip


def has_annotations(scene_dir: Path) -> bool:
    """Whether the scene folder holds ScanNet's three annotation files."""
    paths = annotation_paths(scene_dir)
    return paths.mesh.is_file() and paths.segments.is_file() and paths.aggregation.is_file()


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}  # fmt: skip


def read_ply_vertices(path: Path) -> Dict[str, np.ndarray]:
    """The vertex properties of a PLY file (binary little-endian or ASCII; the vertex element must come first, as
    in ScanNet's meshes): name -> [N] array."""
    path = Path(path)
    if not path.is_file():
        raise ScanNetError(f"{path}: mesh not found")
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ScanNetError(f"{path}: not a PLY file")
        fmt, count, props, element = None, 0, [], None
        while True:
            line = f.readline()
            if not line:
                raise ScanNetError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii", errors="replace").split()
            if not words:
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                element = words[1]
                if element == "vertex":
                    count = int(words[2])
                elif count == 0:
                    raise ScanNetError(f"{path}: the vertex element must come first")
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list" or words[1] not in _PLY_TYPES:
                    raise ScanNetError(f"{path}: unsupported vertex property {' '.join(words[1:])}")
                props.append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] == "end_header":
                break
        if fmt == "binary_little_endian":
            dtype = np.dtype([(name, "<" + t) for name, t in props])
            data = np.frombuffer(f.read(dtype.itemsize * count), dtype=dtype, count=count)
        elif fmt == "ascii":
            rows = np.loadtxt(f, max_rows=count, ndmin=2)
            data = {name: rows[:, k].astype(t) for k, (name, t) in enumerate(props)}
        else:
            raise ScanNetError(f"{path}: PLY format {fmt} not supported (binary_little_endian or ascii)")
    return {name: np.asarray(data[name]) for name, _ in props}


def load_scannet_annotations(
    scene_dir: Path, exclude_classes: Sequence[str] = SCANNET_EXCLUDED_CLASSES, scene_name: Optional[str] = None
) -> ScanNetAnnotations:
    """Read a scene's mesh, segments and aggregation into labelled points (module docstring for the id rule)."""
    paths = annotation_paths(scene_dir, scene_name)
    for path in (paths.mesh, paths.segments, paths.aggregation):
        if not path.is_file():
            raise ScanNetError(f"{path}: ScanNet annotation file not found; download the scene's _vh_clean_2.ply, "
                               f"_vh_clean_2.0.010000.segs.json and .aggregation.json (docs/evaluation.md)")  # fmt: skip
    vertices = read_ply_vertices(paths.mesh)
    try:
        points = np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(np.float32)
    except KeyError:
        raise ScanNetError(f"{paths.mesh}: vertices need x, y, z") from None
    if all(c in vertices for c in ("red", "green", "blue")):
        colors = np.stack([vertices["red"], vertices["green"], vertices["blue"]], axis=1).astype(np.uint8)
    else:
        colors = np.full((points.shape[0], 3), 128, np.uint8)
    segments = _read_json(paths.segments)
    try:
        seg_indices = np.asarray(segments["segIndices"], dtype=np.int64)
    except (KeyError, TypeError, ValueError) as err:
        raise ScanNetError(f"{paths.segments}: expected segIndices [one per vertex] ({err})") from None
    if seg_indices.shape != (points.shape[0],):
        raise ScanNetError(f"{paths.segments}: {seg_indices.shape[0]} segIndices for {points.shape[0]} mesh vertices "
                           f"of {paths.mesh.name}; the files are of different scenes or versions")  # fmt: skip
    excluded = tuple(c.strip().lower() for c in exclude_classes)
    instance = np.full(points.shape[0], UNANNOTATED_ID, np.int32)
    labels: Dict[int, str] = {}
    segment_ids, segment_of_vertex = np.unique(seg_indices, return_inverse=True)
    vertex_id_of_segment = np.full(segment_ids.shape[0], UNANNOTATED_ID, np.int64)
    try:
        groups = _read_json(paths.aggregation)["segGroups"]
        for group in groups:
            object_id, label = int(group["objectId"]), str(group["label"])
            segs = np.asarray(group["segments"], dtype=np.int64)
            # ScanNet assigns every segment to at most one group; a segment id with no vertex is skipped.
            where = np.searchsorted(segment_ids, segs)
            known = (where < segment_ids.shape[0]) & (segment_ids[np.minimum(where, segment_ids.shape[0] - 1)] == segs)
            if label.strip().lower() in excluded:
                vertex_id_of_segment[where[known]] = BACKGROUND_ID
            else:
                vertex_id_of_segment[where[known]] = object_id + 1
                labels[object_id + 1] = label
    except (KeyError, TypeError, ValueError) as err:
        raise ScanNetError(f"{paths.aggregation}: expected segGroups[{{objectId, label, segments}}] ({err})") from None
    instance[:] = vertex_id_of_segment[segment_of_vertex]
    return ScanNetAnnotations(points, colors, instance, labels, excluded)


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text(encoding="utf8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ScanNetError(f"{path}: not a readable JSON file ({err})") from None


# ----------------------------------------------------------------------------------------------------------------
# Writing (converters, tests)


def write_scannet_annotations(
    scene_dir: Path,
    scene_name: str,
    points: np.ndarray,
    colors: np.ndarray,
    segment_of_vertex: np.ndarray,
    groups: Sequence[Mapping],
    faces: Optional[np.ndarray] = None,
) -> ScanNetPaths:
    """Write the three annotation files in ScanNet's layout, atomically.

    Args:
        points: [N, 3] vertices. colors: [N, 3] uint8. segment_of_vertex: [N] segment ids.
        groups: [{"objectId": int, "label": str, "segments": [segment ids]}].
        faces: [F, 3] vertex indices of the mesh triangles (none by default).
    """
    paths = annotation_paths(scene_dir, scene_name)
    points = np.asarray(points, np.float32)
    colors = np.asarray(colors, np.uint8)
    faces = np.zeros((0, 3), np.int32) if faces is None else np.asarray(faces, np.int32)
    vertex = np.empty(points.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                              ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])  # fmt: skip
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"], vertex["green"], vertex["blue"] = colors.T
    vertex["alpha"] = 255
    face = np.empty(faces.shape[0], dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"], face["v"] = 3, faces
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {points.shape[0]}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              f"element face {faces.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n")  # fmt: skip
    with atomic_open(paths.mesh) as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
        f.write(face.tobytes())
    segs = {"params": {"kThresh": "0.0001", "segMinVerts": "20", "minPoints": "750", "maxPoints": "30000",
                       "thinThresh": "0.05", "flatThresh": "0.001", "minLength": "0.02", "maxLength": "1"},
            "sceneId": scene_name, "segIndices": [int(s) for s in segment_of_vertex]}  # fmt: skip
    atomic_write_text(paths.segments, json.dumps(segs) + "\n")
    aggregation = {"sceneId": f"scannet.{scene_name}", "appId": "ilov3splat-ns", "segmentsFile":
                   f"scannet.{paths.segments.name}", "segGroups": [
                       {"id": int(g["objectId"]), "objectId": int(g["objectId"]), "label": str(g["label"]),
                        "segments": [int(s) for s in g["segments"]]} for g in groups]}  # fmt: skip
    atomic_write_text(paths.aggregation, json.dumps(aggregation) + "\n")
    return paths
