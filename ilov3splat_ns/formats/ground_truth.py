"""Instance ground truth of a scene: layout, writers and a validating reader.

The layout (documented in docs/ground_truth.md) lives beside transforms.json in the scene folder:

    instances.json               {"version": 1, "categories": [...], "instances": {"<id>": {"category": ...}}}
    instances/<image stem>.png   uint16 (or 8-bit) grey PNG, one instance id per pixel, 0 = background
    gt_points.npz                points float32 [N, 3] in the transforms.json world frame, instance int32 [N]
    depths/<image stem>.npy      optional float32 [H, W] camera z depth, 0 where nothing is hit

Any scene (synthetic or converted from a benchmark) can provide it; evaluation and oracle supervision read only
this through :func:`load_ground_truth`.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
from PIL import Image

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_open, atomic_write_bytes, atomic_write_text

GROUND_TRUTH_VERSION = 1
INSTANCES_JSON = "instances.json"
INSTANCE_MAP_DIR = "instances"
GT_POINTS_FILE = "gt_points.npz"
DEPTH_DIR = "depths"
BACKGROUND_ID = 0
MAX_INSTANCE_ID = 65535


class GroundTruthError(Ilov3SplatError):
    """Ground truth is malformed; the message names the file and what to fix."""


class GroundTruthFileNotFoundError(GroundTruthError, FileNotFoundError):
    """A required ground-truth file is missing."""


@dataclass
class GroundTruth:
    """Instance ground truth of one scene, as read by :func:`load_ground_truth`."""

    scene_dir: Path
    """Scene folder (the one holding transforms.json)."""
    categories: List[str]
    """Category names, in the order instances.json lists them."""
    instance_categories: Dict[int, str]
    """Instance id (>= 1) -> category name. Id 0 is the background and is not listed."""
    points: Optional[np.ndarray] = None
    """Surface points [N, 3] float32 in the transforms.json world frame, or None if gt_points.npz is absent."""
    point_instance: Optional[np.ndarray] = None
    """Instance id of each point [N] int32, 0 = background."""
    instance_map_paths: Dict[str, Path] = field(default_factory=dict)
    """Image stem (e.g. "frame_00000") -> instances/<stem>.png."""
    depth_paths: Dict[str, Path] = field(default_factory=dict)
    """Image stem -> depths/<stem>.npy, for the views that have one."""

    @property
    def instance_ids(self) -> List[int]:
        """Sorted instance ids (background excluded)."""
        return sorted(self.instance_categories)

    def instances_of_category(self, category: str) -> List[int]:
        """Ids of the instances of one category, sorted."""
        return [i for i in self.instance_ids if self.instance_categories[i] == category]

    def instance_map(self, stem: str) -> np.ndarray:
        """Instance ids of one view [H, W] uint16."""
        if stem not in self.instance_map_paths:
            raise GroundTruthFileNotFoundError(
                f"{self.scene_dir / INSTANCE_MAP_DIR / (stem + '.png')}: no instance map for view '{stem}'"
            )
        return load_instance_map(self.instance_map_paths[stem])

    def depth(self, stem: str) -> np.ndarray:
        """Camera z depth of one view [H, W] float32, 0 where nothing is hit."""
        if stem not in self.depth_paths:
            raise GroundTruthFileNotFoundError(
                f"{self.scene_dir / DEPTH_DIR / (stem + '.npy')}: no depth map for view '{stem}'"
            )
        return load_depth(self.depth_paths[stem])


def save_instance_map(path: Path, instance_map: np.ndarray) -> None:
    """Write an instance map [H, W] (ids 0..65535) as a 16-bit grey PNG, atomically."""
    instance_map = np.asarray(instance_map)
    if instance_map.ndim != 2 or not np.issubdtype(instance_map.dtype, np.integer):
        raise GroundTruthError(
            f"{path}: an instance map must be a 2D integer array, got {instance_map.dtype} {instance_map.shape}"
        )
    if instance_map.size and (instance_map.min() < 0 or instance_map.max() > MAX_INSTANCE_ID):
        raise GroundTruthError(f"{path}: instance ids must lie in 0..{MAX_INSTANCE_ID}")
    with atomic_open(path) as f:
        Image.fromarray(instance_map.astype(np.uint16)).save(f, format="PNG")


def load_instance_map(path: Path) -> np.ndarray:
    """Read an instance map PNG as [H, W] uint16 (16-bit or 8-bit grey PNGs)."""
    path = Path(path)
    if not path.is_file():
        raise GroundTruthFileNotFoundError(f"{path}: instance map not found")
    try:
        with Image.open(path) as image:
            mode = image.mode
            array = np.asarray(image)
    except OSError as err:
        raise GroundTruthError(f"{path}: not a readable PNG ({err})") from None
    # Pillow reads 16-bit grey PNGs as "I;16" (newer) or "I" int32 (older); 8-bit grey as "L".
    if mode not in ("I;16", "I;16B", "I;16L", "I", "L") or array.ndim != 2:
        raise GroundTruthError(
            f"{path}: instance map must be a single-channel 16-bit (or 8-bit) PNG, got mode {mode} "
            f"shape {array.shape}; write it with save_instance_map"
        )
    if array.size and (array.min() < 0 or array.max() > MAX_INSTANCE_ID):
        raise GroundTruthError(f"{path}: instance ids must lie in 0..{MAX_INSTANCE_ID}")
    return array.astype(np.uint16)


def load_depth(path: Path) -> np.ndarray:
    """Read a depth map .npy as [H, W] float32."""
    path = Path(path)
    if not path.is_file():
        raise GroundTruthFileNotFoundError(f"{path}: depth map not found")
    try:
        depth = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise GroundTruthError(f"{path}: not a plain numpy array ({err})") from None
    if depth.dtype != np.float32 or depth.ndim != 2:
        raise GroundTruthError(f"{path}: depth must be float32 [H, W], got {depth.dtype} {depth.shape}")
    return depth


def write_instances_json(
    path: Path,
    instance_categories: Mapping[int, str],
    categories: Optional[Sequence[str]] = None,
    instance_extra: Optional[Mapping[int, Mapping[str, Any]]] = None,
) -> None:
    """Write instances.json atomically.

    Args:
        path: target file.
        instance_categories: instance id (>= 1) -> category name.
        categories: category order; defaults to first appearance in increasing instance id.
        instance_extra: optional extra per-instance keys (e.g. shape, colour); readers ignore them.
    """
    ids = sorted(int(i) for i in instance_categories)
    if categories is None:
        categories = list(dict.fromkeys(instance_categories[i] for i in ids))
    instances = {}
    for i in ids:
        entry: Dict[str, Any] = {"category": instance_categories[i]}
        if instance_extra and i in instance_extra:
            entry.update({k: v for k, v in instance_extra[i].items() if k != "category"})
        instances[str(i)] = entry
    document = {"version": GROUND_TRUTH_VERSION, "categories": list(categories), "instances": instances}
    atomic_write_text(path, json.dumps(document, indent=2) + "\n")


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An uncompressed .npz with fixed zip timestamps, so equal arrays give equal bytes (np.savez stamps the
    current time). np.load reads it like any .npz."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            array_buffer = io.BytesIO()
            np.lib.format.write_array(array_buffer, np.ascontiguousarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            archive.writestr(info, array_buffer.getvalue())
    return buffer.getvalue()


def save_gt_points(path: Path, points: np.ndarray, point_instance: np.ndarray) -> None:
    """Write gt_points.npz atomically: points float32 [N, 3], instance int32 [N]."""
    points = np.asarray(points, dtype=np.float32)
    point_instance = np.asarray(point_instance, dtype=np.int32)
    if points.ndim != 2 or points.shape[1] != 3 or point_instance.shape != (points.shape[0],):
        raise GroundTruthError(
            f"{path}: need points [N, 3] and instance [N], got {points.shape} and {point_instance.shape}"
        )
    atomic_write_bytes(path, npz_bytes({"points": points, "instance": point_instance}))


def _read_instances_json(path: Path) -> tuple:
    if not path.is_file():
        raise GroundTruthFileNotFoundError(
            f"{path}: not found; a scene's ground truth needs instances.json (see docs/ground_truth.md)"
        )
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise GroundTruthError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(document, dict):
        raise GroundTruthError(f"{path}: top level must be an object with 'version', 'categories', 'instances'")
    if "version" not in document and document and all(isinstance(v, str) for v in document.values()):
        # The plain form {"<id>": "<category>"}: categories in order of first appearance by increasing id.
        ordered = sorted(document.items(), key=lambda item: int(item[0]) if item[0].isdigit() else -1)
        document = {
            "version": GROUND_TRUTH_VERSION,
            "categories": list(dict.fromkeys(category for _, category in ordered)),
            "instances": {key: {"category": category} for key, category in ordered},
        }
    if document.get("version") != GROUND_TRUTH_VERSION:
        raise GroundTruthError(
            f"{path}: unsupported version {document.get('version')!r}, expected {GROUND_TRUTH_VERSION}"
        )
    categories = document.get("categories")
    if not isinstance(categories, list) or not all(isinstance(c, str) and c for c in categories):
        raise GroundTruthError(f"{path}: 'categories' must be a list of non-empty strings")
    if len(set(categories)) != len(categories):
        raise GroundTruthError(f"{path}: 'categories' has duplicates")
    instances = document.get("instances")
    if not isinstance(instances, dict):
        raise GroundTruthError(f"{path}: 'instances' must map instance id strings to {{\"category\": ...}}")
    instance_categories: Dict[int, str] = {}
    for key, entry in instances.items():
        if not (isinstance(key, str) and key.isdigit() and 1 <= int(key) <= MAX_INSTANCE_ID):
            raise GroundTruthError(
                f"{path}: instance id {key!r} must be an integer string in 1..{MAX_INSTANCE_ID} (0 is the background)"
            )
        if not isinstance(entry, dict) or not isinstance(entry.get("category"), str):
            raise GroundTruthError(f"{path}: instance {key} needs a string 'category'")
        if entry["category"] not in categories:
            raise GroundTruthError(
                f"{path}: instance {key} has category {entry['category']!r} that is not in 'categories'"
            )
        instance_categories[int(key)] = entry["category"]
    return categories, instance_categories


def _read_gt_points(path: Path, known_ids: set) -> tuple:
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = {"points", "instance"} - set(archive.files)
            if missing:
                raise GroundTruthError(f"{path}: missing array(s) {sorted(missing)}; need 'points' and 'instance'")
            points, point_instance = archive["points"], archive["instance"]
    except (ValueError, zipfile.BadZipFile, OSError) as err:
        if isinstance(err, GroundTruthError):
            raise
        raise GroundTruthError(f"{path}: not a readable .npz of plain arrays ({err})") from None
    if points.dtype != np.float32 or points.ndim != 2 or points.shape[1] != 3:
        raise GroundTruthError(f"{path}: 'points' must be float32 [N, 3], got {points.dtype} {points.shape}")
    if point_instance.dtype != np.int32 or point_instance.shape != (points.shape[0],):
        raise GroundTruthError(
            f"{path}: 'instance' must be int32 [N] with N = {points.shape[0]}, got "
            f"{point_instance.dtype} {point_instance.shape}"
        )
    if not np.isfinite(points).all():
        raise GroundTruthError(f"{path}: 'points' has non-finite values")
    unknown = sorted(set(np.unique(point_instance).tolist()) - known_ids - {BACKGROUND_ID})
    if unknown:
        raise GroundTruthError(f"{path}: instance ids {unknown[:10]} are not in {INSTANCES_JSON}")
    return points, point_instance


def load_gt_points(path: Path, instances_json: Path) -> tuple:
    """Read and validate a gt_points.npz given outside a scene's layout (e.g. `--gt`): points float32 [N, 3],
    instance int32 [N], every id listed in `instances_json` (an unlisted id would be scored as an extra instance).

    Returns:
        (points [N, 3] float32, instance [N] int32).
    """
    path = Path(path)
    if not path.is_file():
        raise GroundTruthFileNotFoundError(f"{path}: not found; pass a gt_points.npz (docs/ground_truth.md)")
    _, instance_categories = _read_instances_json(Path(instances_json))
    return _read_gt_points(path, set(instance_categories))


def _frame_sizes(scene_dir: Path) -> Optional[Dict[str, tuple]]:
    """Image stem -> (h, w) from transforms.json, or None without one."""
    transforms_path = scene_dir / "transforms.json"
    if not transforms_path.is_file():
        return None
    try:
        meta = json.loads(transforms_path.read_text(encoding="utf-8"))
        sizes = {}
        for frame in meta["frames"]:
            h = int(frame.get("h", meta.get("h", 0)))
            w = int(frame.get("w", meta.get("w", 0)))
            sizes[Path(frame["file_path"]).stem] = (h, w)
        return sizes
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise GroundTruthError(f"{transforms_path}: cannot read frames and sizes ({err!r})") from None


def load_ground_truth(
    scene_dir: Path, require_points: bool = True, require_instance_maps: bool = True, check_maps: bool = True
) -> GroundTruth:
    """Read and validate a scene's instance ground truth (layout in docs/ground_truth.md).

    Args:
        scene_dir: scene folder holding instances.json (and transforms.json).
        require_points: fail if gt_points.npz is missing (otherwise GroundTruth.points is None).
        require_instance_maps: fail if instances/ has no maps.
        check_maps: open every instance map and check its size against transforms.json and its ids against
            instances.json (one pass over the PNGs).

    Raises:
        GroundTruthFileNotFoundError: a required file is missing.
        GroundTruthError: a file is malformed; the message names it.
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise GroundTruthFileNotFoundError(f"{scene_dir}: scene folder not found")
    instances_path = scene_dir / INSTANCES_JSON
    categories, instance_categories = _read_instances_json(instances_path)
    known_ids = set(instance_categories)

    points = point_instance = None
    points_path = scene_dir / GT_POINTS_FILE
    if points_path.is_file():
        points, point_instance = _read_gt_points(points_path, known_ids)
    elif require_points:
        raise GroundTruthFileNotFoundError(
            f"{points_path}: not found; need points float32 [N, 3] and instance int32 [N] (docs/ground_truth.md)"
        )

    map_dir = scene_dir / INSTANCE_MAP_DIR
    instance_map_paths = {p.stem: p for p in sorted(map_dir.glob("*.png"))} if map_dir.is_dir() else {}
    if require_instance_maps and not instance_map_paths:
        raise GroundTruthFileNotFoundError(f"{map_dir}: no instance maps (<image stem>.png) found")
    depth_dir = scene_dir / DEPTH_DIR
    depth_paths = {p.stem: p for p in sorted(depth_dir.glob("*.npy"))} if depth_dir.is_dir() else {}

    if check_maps and instance_map_paths:
        frame_sizes = _frame_sizes(scene_dir)
        for stem, path in instance_map_paths.items():
            instance_map = load_instance_map(path)
            if frame_sizes is not None:
                if stem not in frame_sizes:
                    raise GroundTruthError(f"{path}: no frame of transforms.json has image stem '{stem}'")
                if frame_sizes[stem] != instance_map.shape:
                    raise GroundTruthError(
                        f"{path}: size {instance_map.shape} (h, w) differs from the image's "
                        f"{frame_sizes[stem]} in transforms.json"
                    )
            unknown = sorted(set(np.unique(instance_map).tolist()) - known_ids - {BACKGROUND_ID})
            if unknown:
                raise GroundTruthError(f"{path}: instance ids {unknown[:10]} are not in {INSTANCES_JSON}")

    return GroundTruth(
        scene_dir=scene_dir,
        categories=categories,
        instance_categories=instance_categories,
        points=points,
        point_instance=point_instance,
        instance_map_paths=instance_map_paths,
        depth_paths=depth_paths,
    )
