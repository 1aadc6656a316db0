"""LERF-OVS labels as released with LangSplat: `label/<scene>/frame_XXXXX.json`, one file per annotated frame.

    {"info": {"name": "frame_00041.jpg", "width": 986, "height": 728, ...},
     "objects": [{"category": "red toy chair", "segmentation": [[x, y], ...], "bbox": [x1, y1, x2, y2],
                  "area": 24436.5, ...}, ...]}

Coordinates are image pixels at the label's `width` x `height`, x to the right, y down, with the image's top-left
corner at (0, 0): pixel (col i, row j) covers [i, i+1) x [j, j+1), its centre is (i + 0.5, j + 0.5).

**Pixel-centre rule** (what `fill_polygon` does): a pixel belongs to an object when its centre lies inside the
polygon by the even-odd rule; a centre exactly on an edge is inside for left / top edges and outside for right /
bottom ones (half-open spans), so two polygons sharing an edge never both claim a pixel. The filled pixel count then
approximates the polygon's area (`area`, the shoelace area the annotation tool stores) with an error that is a
fraction of the perimeter, not a full boundary ring (filling every touched pixel would add about half the
perimeter). Objects of the same category in a frame are unioned (`LerfFrameLabel.category_masks`).

Labelled frames are matched to dataset frames by image name without extension (`info.name`'s stem, else the JSON
file's). No nerfstudio and no producer is imported here.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence

import numpy as np

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_write_text

LABEL_DIR_NAME = "label"
"""LERF-OVS keeps the labels of scene `<root>/<scene>` in `<root>/label/<scene>/`."""


class LerfLabelError(Ilov3SplatError):
    """A LERF-OVS label file or folder is missing or malformed; the message names it."""


@dataclass
class LerfObject:
    """One annotated object of a frame."""

    category: str
    """The text query naming it, e.g. "red toy chair"."""
    polygon: np.ndarray
    """[P, 2] float64 (x, y) vertices in label pixels, P >= 3."""
    bbox: Optional[List[float]] = None
    """[x1, y1, x2, y2] as annotated (not used for filling)."""
    area: Optional[float] = None
    """The annotator's polygon area in pixels² (not used for filling)."""


@dataclass
class LerfFrameLabel:
    """The labels of one annotated frame."""

    path: Path
    """The JSON file."""
    image_name: str
    """info.name, e.g. "frame_00041.jpg"."""
    width: int
    """Label resolution W (info.width): the frame is rendered and filled at this size."""
    height: int
    """Label resolution H (info.height)."""
    objects: List[LerfObject] = field(default_factory=list)
    """Annotated objects, in file order."""

    @property
    def stem(self) -> str:
        """Image name without extension, the key matched against the dataset's frames."""
        return Path(self.image_name).stem

    @property
    def categories(self) -> List[str]:
        """Distinct categories in first-appearance order."""
        return list(dict.fromkeys(obj.category for obj in self.objects))

    def category_masks(self) -> Dict[str, np.ndarray]:
        """Category -> bool [height, width], the union of that category's filled polygons."""
        masks: Dict[str, np.ndarray] = {}
        for obj in self.objects:
            filled = fill_polygon(obj.polygon, self.height, self.width)
            masks[obj.category] = masks[obj.category] | filled if obj.category in masks else filled
        return masks


def polygon_area(polygon: np.ndarray) -> float:
    """Shoelace area of a closed polygon [P, 2] (absolute value; self-intersections count by signed winding)."""
    p = np.asarray(polygon, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def fill_polygon(polygon: np.ndarray, height: int, width: int) -> np.ndarray:
    """bool [height, width]: pixels whose centre is inside the closed polygon [P, 2] (x, y), by the even-odd rule
    with half-open spans (the module's pixel-centre rule). Vertices outside the image are fine (clipped)."""
    p = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    mask = np.zeros((height, width), dtype=bool)
    if p.shape[0] < 3 or height <= 0 or width <= 0:
        return mask
    x0, y0 = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    row_lo = max(int(math.floor(y0.min() - 0.5)), 0)
    row_hi = min(int(math.ceil(y0.max() + 0.5)), height)
    if row_lo >= row_hi:
        return mask
    ys = np.arange(row_lo, row_hi, dtype=np.float64)[:, None] + 0.5  # [R, 1] scanline through the pixel centres
    # An edge crosses the scanline when exactly one endpoint is at or above it (half-open in y: a vertex on the
    # line is counted once, horizontal edges never).
    crosses = (y0[None] <= ys) != (y1[None] <= ys)  # [R, E]
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = x0[None] + (ys - y0[None]) * (x1 - x0)[None] / (y1 - y0)[None]
    xs = np.sort(np.where(crosses, xs, np.inf), axis=1)
    # Even-odd: fill between crossings 0-1, 2-3, ...; columns whose centre i + 0.5 lies in [x_a, x_b).
    start = np.clip(np.ceil(xs[:, 0::2] - 0.5), 0, width).astype(np.int64)
    stop = np.clip(np.ceil(xs[:, 1::2] - 0.5), 0, width).astype(np.int64) if xs.shape[1] > 1 else start
    start = start[:, : stop.shape[1]]
    diff = np.zeros((row_hi - row_lo, width + 1), dtype=np.int64)
    rows = np.broadcast_to(np.arange(row_hi - row_lo)[:, None], start.shape)
    np.add.at(diff, (rows, start), 1)
    np.add.at(diff, (rows, stop), -1)
    mask[row_lo:row_hi] = np.cumsum(diff[:, :width], axis=1) > 0
    return mask


def read_frame_label(path: Path) -> LerfFrameLabel:
    """Read and check one `frame_XXXXX.json`."""
    path = Path(path)
    if not path.is_file():
        raise LerfLabelError(f"{path}: LERF-OVS label file not found")
    try:
        data = json.loads(path.read_text(encoding="utf8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LerfLabelError(f"{path}: not a JSON file ({err})") from None
    try:
        info = data["info"]
        width, height = int(info["width"]), int(info["height"])
        name = str(info.get("name") or path.with_suffix(".jpg").name)
        raw_objects = data["objects"]
    except (KeyError, TypeError, ValueError) as err:
        raise LerfLabelError(f"{path}: expected info{{name,width,height}} and objects[] ({type(err).__name__}: "
                             f"{err})")  # fmt: skip
    if width <= 0 or height <= 0:
        raise LerfLabelError(f"{path}: info.width and info.height must be positive, got {width} x {height}")
    objects = []
    for k, obj in enumerate(raw_objects):
        try:
            category = str(obj["category"]).strip()
            polygon = np.asarray(obj["segmentation"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise LerfLabelError(f"{path}: objects[{k}] needs a category and a segmentation polygon [[x, y], ...] "
                                 f"({type(err).__name__}: {err})")  # fmt: skip
        if polygon.ndim == 3 and polygon.shape[0] == 1:
            polygon = polygon[0]  # [[[x, y], ...]]: one polygon wrapped in a list
        if polygon.ndim == 1 and polygon.size % 2 == 0:
            polygon = polygon.reshape(-1, 2)  # COCO's flat [x1, y1, x2, y2, ...]
        if not category or polygon.ndim != 2 or polygon.shape[1] != 2 or polygon.shape[0] < 3:
            raise LerfLabelError(f"{path}: objects[{k}] ({category or 'no category'}): segmentation must be a polygon "
                                 f"of >= 3 [x, y] points, got shape {polygon.shape}")  # fmt: skip
        if not np.isfinite(polygon).all():
            raise LerfLabelError(f"{path}: objects[{k}] ({category}): polygon has non-finite coordinates")
        area = obj.get("area")
        objects.append(LerfObject(category, polygon, obj.get("bbox"), float(area) if area is not None else None))
    return LerfFrameLabel(path, name, width, height, objects)


def find_label_dir(scene_dir: Path) -> Optional[Path]:
    """The label folder of a scene: `SCENE/label/` or LERF-OVS's `SCENE/../label/<scene name>/`, if present."""
    scene_dir = Path(scene_dir)
    for candidate in (scene_dir / LABEL_DIR_NAME, scene_dir.parent / LABEL_DIR_NAME / scene_dir.name):
        if candidate.is_dir() and any(candidate.glob("*.json")):
            return candidate
    return None


def load_lerf_labels(label_dir: Path) -> Dict[str, LerfFrameLabel]:
    """Image stem -> frame label, for every `*.json` of a label folder (sorted by file name)."""
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise LerfLabelError(f"{label_dir}: no such LERF-OVS label folder; pass label/<scene>/ (docs/evaluation.md)")
    labels: Dict[str, LerfFrameLabel] = {}
    for path in sorted(label_dir.glob("*.json")):
        frame = read_frame_label(path)
        if frame.stem in labels:
            raise LerfLabelError(f"{path}: labels frame '{frame.stem}' again (also {labels[frame.stem].path.name})")
        labels[frame.stem] = frame
    if not labels:
        raise LerfLabelError(f"{label_dir}: no frame_XXXXX.json label files in this folder")
    return labels


def match_labelled_frames(labels: Dict[str, LerfFrameLabel], image_stems: Sequence[str]) -> List[str]:
    """The labelled stems, in label order, after checking each is a frame of the dataset (any split)."""
    known = set(image_stems)
    missing = [stem for stem in labels if stem not in known]
    if missing:
        frame = labels[missing[0]]
        raise LerfLabelError(f"{frame.path}: labels image '{frame.image_name}', which is no frame of the dataset "
                             f"({len(missing)} of {len(labels)} labelled frames unmatched); frames are matched by "
                             f"image name without extension")  # fmt: skip
    return list(labels)


# ----------------------------------------------------------------------------------------------------------------
# Writing (converters, tests)


def trace_mask_polygons(mask: np.ndarray, upsample: int = 8, min_pixels: int = 1) -> List[np.ndarray]:
    """Outer outlines of the connected parts of a bool [H, W] mask as polygons [P, 2] in label pixels.

    OpenCV's contour follower walks the centres of boundary pixels, half a pixel inside the true outline; tracing
    the mask upsampled `upsample` times shrinks that gap to 0.5 / upsample pixels, so `fill_polygon` of the result
    gives back the mask up to a thin fraction of its boundary. Holes are not traced (LERF-OVS objects have none).
    """
    import cv2

    mask = np.asarray(mask, dtype=bool)
    big = np.kron(mask.astype(np.uint8), np.ones((upsample, upsample), dtype=np.uint8))
    contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polygons = []
    for contour in contours:
        points = contour.reshape(-1, 2).astype(np.float64)
        polygon = (points + 0.5) / upsample  # sub-pixel centre -> label pixel coordinates
        if points.shape[0] >= 3 and polygon_area(polygon) >= min_pixels * 0.25:
            polygons.append(polygon)
    return polygons


def write_frame_label(path: Path, image_name: str, width: int, height: int, objects: Iterable[LerfObject]) -> None:
    """Write one label file in LERF-OVS's layout (bbox and area computed when missing), atomically."""
    entries = []
    for group, obj in enumerate(objects, start=1):
        polygon = np.asarray(obj.polygon, dtype=np.float64)
        bbox = obj.bbox or [float(polygon[:, 0].min()), float(polygon[:, 1].min()), float(polygon[:, 0].max()),
                            float(polygon[:, 1].max())]  # fmt: skip
        area = obj.area if obj.area is not None else polygon_area(polygon)
        entries.append({"category": obj.category, "group": group, "segmentation": polygon.round(3).tolist(),
                        "area": area, "bbox": bbox, "iscrowd": 0})  # fmt: skip
    data = {"info": {"name": image_name, "width": int(width), "height": int(height), "depth": 3, "note": ""},
            "objects": entries}  # fmt: skip
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
