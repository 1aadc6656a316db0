"""Synthetic table-top scene generator: a nerfstudio-format scene with exact depth and instance ground truth.

A square table top carries a few coloured primitives (spheres, boxes, cylinders, cones) whose categories are
known, including two instances of one category, and optionally small uncategorised clutter (labelled background).
Views on a ring/hemisphere look at the table centre; images are ray cast analytically (Lambertian shading, ambient
term, hard shadows, optional supersampling), so depth and instance maps are exact at each pixel-centre ray. The
backdrop is transparent (RGBA, the demo) or an opaque light colour that no geometry covers
(`open_backdrop_scene`, the held-out variant: scenes unlike the demo).

Output folder (see docs/ground_truth.md for the ground-truth part):

    transforms.json           nerfstudio format, camera_model OPENCV with zero distortion, OpenGL camera-to-world
    images/frame_00000.png    RGB
    sparse_pc.ply             coloured surface points (like SfM points) for splatfacto's initialisation
    depths/frame_00000.npy    float32 camera z depth, 0 where nothing is hit
    instances/frame_00000.png uint16 instance ids, 0 = table and backdrop
    instances.json            instance id -> category
    gt_points.npz             surface points with instance ids, transforms.json world frame
    synthetic_scene.json      generator config and the analytic primitives (for debugging and tests)

Usage: ``ilov3splat-synthetic --output-dir DIR [--seed 0] [--num-views 20] ...``
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import tyro
from PIL import Image

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats.ground_truth import (
    DEPTH_DIR,
    GT_POINTS_FILE,
    INSTANCE_MAP_DIR,
    INSTANCES_JSON,
    save_gt_points,
    save_instance_map,
    write_instances_json,
)
from ilov3splat_ns.synthetic.primitives import (
    Box,
    Cone,
    Cylinder,
    Primitive,
    Sphere,
    TableTop,
    allocate_counts,
    cast_rays,
)
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.processes import exit_on_termination_signals, process_alive

SCENE_MARKER = "synthetic_scene.json"
"""File that marks a folder as written by this generator (only such folders are replaced by --overwrite)."""
SPARSE_PC_FILE = "sparse_pc.ply"
IMAGE_DIR = "images"
RAY_CHUNK = 1 << 17
"""Rays cast at once; bounds the float64 temporaries to some hundred MB."""


class SyntheticSceneError(Ilov3SplatError):
    """Bad generator configuration or output folder; the message names the flag and how to fix it."""


class SceneExistsError(SyntheticSceneError, FileExistsError):
    """The output folder exists and is not empty."""


@dataclass(frozen=True)
class CategorySpec:
    """How to build an instance of one category."""

    shape: Literal["sphere", "box", "cylinder", "cone"]
    """Primitive type."""
    albedo: Tuple[float, float, float]
    """Linear RGB albedo in [0, 1]."""
    size: Tuple[float, ...]
    """Sphere (radius,); box (half x, half y, half z); cylinder and cone (radius, height)."""


CATALOG: Dict[str, CategorySpec] = {
    "red ball": CategorySpec("sphere", (0.85, 0.12, 0.10), (0.11,)),
    "blue box": CategorySpec("box", (0.12, 0.25, 0.85), (0.09, 0.09, 0.09)),
    "green cylinder": CategorySpec("cylinder", (0.15, 0.70, 0.20), (0.07, 0.24)),
    "yellow cone": CategorySpec("cone", (0.95, 0.80, 0.10), (0.09, 0.22)),
    "purple box": CategorySpec("box", (0.55, 0.20, 0.70), (0.12, 0.06, 0.05)),
    "white ball": CategorySpec("sphere", (0.92, 0.92, 0.90), (0.08,)),
    "green box": CategorySpec("box", (0.20, 0.62, 0.28), (0.08, 0.08, 0.08)),
    "orange brick": CategorySpec("box", (0.95, 0.45, 0.08), (0.11, 0.05, 0.045)),
}
"""Known categories. Names are plain noun phrases so that text queries can name them."""


@dataclass
class SyntheticSceneConfig:
    """Configuration of the synthetic table-top scene."""

    seed: int = 0
    """Random seed: jitters the object layout, sizes and views, and the point samples. Same seed, same bytes."""
    num_views: int = 20
    """Number of rendered views (nerfstudio's default 0.9 split of 20 gives 18 train, 2 eval)."""
    width: int = 128
    """Image width in pixels."""
    height: int = 96
    """Image height in pixels."""
    fov_x_deg: float = 55.0
    """Horizontal field of view in degrees (square pixels: fl_y = fl_x)."""
    camera_radius_range: Tuple[float, float] = (1.3, 1.7)
    """Range of camera distances to the table centre."""
    elevation_range_deg: Tuple[float, float] = (20.0, 55.0)
    """Range of camera elevations above the table plane, degrees."""
    categories: Tuple[str, ...] = ("red ball", "blue box", "green cylinder", "red ball", "yellow cone")
    """Category of each instance, in instance-id order (ids 1..K): red ball, blue box, green cylinder, yellow cone,
    purple box, white ball, green box, orange brick."""
    placement_radius: float = 0.45
    """Object centres are placed within this distance of the table centre."""
    min_gap: float = 0.05
    """Minimum gap between the footprints of two objects."""
    touching: int = 0
    """Objects (from the second on, in instance-id order) placed in contact with an earlier object of another
    category: footprint circles touching (gap 0), so they touch or nearly and occlude each other in many views."""
    same_category_min_distance: float = 0.35
    """Minimum distance between the centres of two instances of the same category."""
    size_jitter: float = 0.15
    """Relative random change of each object's size, uniform in +-size_jitter."""
    table_half_size: float = 0.75
    """Half side of the square table top (the table is the plane z = 0)."""
    table_color: Tuple[float, float, float] = (0.62, 0.47, 0.32)
    """Table albedo."""
    table_color_alt: Tuple[float, float, float] = (0.50, 0.37, 0.24)
    """Second albedo of the table's checker pattern (texture gives multi-view photometric cues)."""
    table_checker_size: float = 0.125
    """Side of the table's checker squares; 0 for a plain table."""
    backdrop_color: Tuple[float, float, float] = (0.80, 0.85, 0.92)
    """Colour of rays that hit nothing."""
    light_direction: Tuple[float, float, float] = (0.4, -0.3, 1.0)
    """Direction towards the directional light (normalised)."""
    ambient: float = 0.3
    """Ambient term; the Lambertian term is scaled by 1 - ambient."""
    shadows: bool = True
    """Cast hard shadows from the directional light."""
    transparent_backdrop: bool = True
    """Write RGBA images whose backdrop is transparent: nothing is there, so nothing should be reconstructed."""
    supersample: int = 2
    """Colour rays per pixel side (anti-aliasing); depth and instance maps use the pixel-centre ray only."""
    num_sparse_points: int = 3000
    """Points in sparse_pc.ply (splatfacto's initial Gaussians)."""
    sparse_point_noise: float = 0.002
    """Standard deviation of the Gaussian noise added to sparse_pc.ply positions (SfM-like)."""
    num_gt_points: int = 20000
    """Points in gt_points.npz (exact surface samples)."""
    table_point_fraction: float = 0.3
    """Fraction of the sparse and ground-truth points on the table; the rest are split over objects by area."""
    clutter: int = 0
    """Small uncategorised objects (grey-brown pebbles and blocks) scattered on the table, labelled background
    (instance 0): no query names them, so a selection must leave them out."""
    clutter_size: Tuple[float, float] = (0.025, 0.045)
    """Range of the clutter objects' radius / half side."""


CLUTTER_CATEGORY = "clutter"
"""Category of the clutter objects in synthetic_scene.json (their instance id is 0, like the table's)."""


def open_backdrop_scene(seed: int = 0, **overrides) -> SyntheticSceneConfig:
    """The held-out variant (scenes unlike the demo): six objects (two categories twice), three clutter objects, an opaque light
    backdrop that no geometry covers (RGB images, no alpha), cameras from 15 to 70 degrees of elevation, 24 views
    160x160 and 17k seed points. Keyword arguments override fields (e.g. a smaller size for tests)."""
    fields_ = dict(
        seed=seed, num_views=24, width=160, height=160,
        categories=("red ball", "blue box", "green cylinder", "red ball", "yellow cone", "blue box"),
        placement_radius=0.5, elevation_range_deg=(15.0, 70.0), transparent_backdrop=False,
        num_sparse_points=17000, clutter=3,
    )  # fmt: skip
    fields_.update(overrides)
    return SyntheticSceneConfig(**fields_)


def clutter_scene(seed: int = 0, **overrides) -> SyntheticSceneConfig:
    """The cluttered held-out variant: open_backdrop_scene's backdrop, cameras and size with ten objects
    of eight categories ("red ball" and "green box" twice), five of them placed touching an earlier object, on a
    tighter table area, plus three uncategorised clutter objects. Keyword arguments override fields."""
    fields_ = dict(
        categories=("red ball", "blue box", "green cylinder", "yellow cone", "green box", "purple box",
                    "white ball", "orange brick", "red ball", "green box"),
        placement_radius=0.5, min_gap=0.02, same_category_min_distance=0.3, touching=5,
    )  # fmt: skip
    fields_.update(overrides)
    return open_backdrop_scene(seed, **fields_)


PRESETS = {"open-backdrop": open_backdrop_scene, "clutter": clutter_scene}
"""The generator's presets other than the demo (`--preset`)."""


@dataclass(frozen=True)
class SceneObject:
    """One primitive of the scene with its ground-truth identity."""

    instance_id: int
    """Instance id (0 for the table)."""
    category: str
    """Category name ("table" for the table)."""
    primitive: Primitive
    """Geometry."""
    albedo: Tuple[float, float, float]
    """Linear RGB albedo."""


@dataclass(frozen=True)
class Camera:
    """A pinhole view: OpenGL camera-to-world (camera looks down -z, y up) and intrinsics."""

    camera_to_world: np.ndarray
    """[4, 4] float64."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def validate_config(config: SyntheticSceneConfig) -> None:
    """Raise SyntheticSceneError naming the flag if the config cannot give a valid scene."""

    def fail(flag: str, message: str) -> None:
        raise SyntheticSceneError(f"--{flag.replace('_', '-')}: {message}")

    if config.num_views < 1:
        fail("num_views", f"must be >= 1, got {config.num_views}")
    if config.width < 2 or config.height < 2:
        fail("width", f"image must be at least 2x2, got {config.width}x{config.height}")
    if not 1.0 <= config.fov_x_deg <= 170.0:
        fail("fov_x_deg", f"must lie in [1, 170], got {config.fov_x_deg}")
    r_lo, r_hi = config.camera_radius_range
    if not 0.0 < r_lo <= r_hi:
        fail("camera_radius_range", f"need 0 < min <= max, got {config.camera_radius_range}")
    e_lo, e_hi = config.elevation_range_deg
    if not 0.0 < e_lo <= e_hi < 90.0:
        fail(
            "elevation_range_deg",
            f"need 0 < min <= max < 90 (cameras above the table), got {config.elevation_range_deg}",
        )
    if not config.categories:
        fail("categories", "need at least one category")
    unknown = [c for c in config.categories if c not in CATALOG]
    if unknown:
        fail("categories", f"unknown {unknown}; choose from {sorted(CATALOG)}")
    if config.placement_radius < 0 or config.min_gap < 0 or config.same_category_min_distance < 0:
        fail("placement_radius", "placement radius, --min-gap and --same-category-min-distance must be >= 0")
    if not 0.0 <= config.size_jitter < 1.0:
        fail("size_jitter", f"must lie in [0, 1), got {config.size_jitter}")
    if config.table_half_size <= config.placement_radius:
        fail("table_half_size", f"must exceed --placement-radius ({config.placement_radius})")
    if config.table_checker_size < 0:
        fail("table_checker_size", "must be >= 0")
    if not 0.0 <= config.ambient <= 1.0:
        fail("ambient", f"must lie in [0, 1], got {config.ambient}")
    if np.linalg.norm(config.light_direction) == 0.0:
        fail("light_direction", "must be non-zero")
    if config.supersample < 1:
        fail("supersample", f"must be >= 1, got {config.supersample}")
    if config.num_sparse_points < 1 or config.num_gt_points < 1:
        fail("num_sparse_points", "--num-sparse-points and --num-gt-points must be >= 1")
    if config.sparse_point_noise < 0:
        fail("sparse_point_noise", "must be >= 0")
    if not 0.0 <= config.table_point_fraction < 1.0:
        fail("table_point_fraction", f"must lie in [0, 1), got {config.table_point_fraction}")
    if config.clutter < 0:
        fail("clutter", f"must be >= 0, got {config.clutter}")
    if not 0 <= config.touching < len(config.categories):
        fail("touching", f"must lie in [0, {len(config.categories) - 1}], got {config.touching}")
    c_lo, c_hi = config.clutter_size
    if not 0.0 < c_lo <= c_hi:
        fail("clutter_size", f"need 0 < min <= max, got {config.clutter_size}")


def _rng(seed: int, stream: int) -> np.random.Generator:
    """Independent stream per purpose, so that e.g. changing the point count leaves the layout unchanged."""
    return np.random.default_rng([seed, stream])


def build_layout(config: SyntheticSceneConfig) -> List[SceneObject]:
    """The table (instance 0, first), the objects (instances 1..K in config.categories order), then the clutter
    (instance 0, category "clutter")."""
    validate_config(config)
    rng = _rng(config.seed, 0)
    objects = [SceneObject(0, "table", TableTop(0.0, config.table_half_size), tuple(config.table_color))]
    placed: List[Tuple[np.ndarray, float, str]] = []  # (xy centre, footprint radius, category)

    def place(footprint: float, category: str, radius: float, touch: bool = False) -> Tuple[float, float]:
        partners = [p for p in placed if p[2] != category]
        for _ in range(2000):
            if touch and partners:
                # In contact with a random earlier object: footprint circles touching, the gap rule waived for it.
                partner_xy, partner_fp, _ = partners[int(rng.integers(len(partners)))]
                phi = 2.0 * math.pi * rng.random()
                xy = partner_xy + (footprint + partner_fp) * np.array([math.cos(phi), math.sin(phi)])
                if np.linalg.norm(xy) > radius:
                    continue
            else:
                partner_xy = None
                rho = radius * math.sqrt(rng.random())
                phi = 2.0 * math.pi * rng.random()
                xy = np.array([rho * math.cos(phi), rho * math.sin(phi)])
            clear = all(
                np.linalg.norm(xy - other_xy) >= footprint + other_fp + (
                    -1e-9 if other_xy is partner_xy else config.min_gap)
                and (other_cat != category or np.linalg.norm(xy - other_xy) >= config.same_category_min_distance)
                for other_xy, other_fp, other_cat in placed
            )  # fmt: skip
            if clear:
                break
        else:
            flag = "--clutter" if category.startswith(CLUTTER_CATEGORY) else "--categories"
            raise SyntheticSceneError(
                f"{flag}: could not place {len(config.categories)} objects and {config.clutter} clutter objects "
                f"apart on the table; use fewer objects or a larger --placement-radius / smaller --min-gap"
            )
        placed.append((xy, footprint, category))
        return float(xy[0]), float(xy[1])

    touching = set(range(2, 2 + config.touching))  # instance ids placed in contact with an earlier object
    for instance_id, category in enumerate(config.categories, start=1):
        spec = CATALOG[category]
        scale = 1.0 + config.size_jitter * rng.uniform(-1.0, 1.0)
        size = tuple(s * scale for s in spec.size)
        yaw = float(rng.uniform(0.0, 0.5 * math.pi))
        footprint = math.hypot(size[0], size[1]) if spec.shape == "box" else size[0]
        x, y = place(footprint, category, config.placement_radius, touch=instance_id in touching)
        if spec.shape == "sphere":
            prim: Primitive = Sphere((x, y, size[0]), size[0])
        elif spec.shape == "box":
            prim = Box((x, y, size[2]), (size[0], size[1], size[2]), yaw=yaw, include_bottom=False)
        elif spec.shape == "cylinder":
            prim = Cylinder((x, y, 0.0), size[0], size[1], include_bottom=False)
        else:
            prim = Cone((x, y, 0.0), size[0], size[1], include_bottom=False)
        objects.append(SceneObject(instance_id, category, prim, spec.albedo))
    # Clutter: its own random stream, so adding clutter leaves the objects where they were.
    rng = _rng(config.seed, 5)
    clutter_radius = 0.5 * (config.placement_radius + config.table_half_size)
    for k in range(config.clutter):
        size = float(rng.uniform(*config.clutter_size))
        grey = float(rng.uniform(0.35, 0.6))
        albedo = (grey, 0.9 * grey, 0.75 * grey)  # grey-brown, unlike every catalogue colour
        yaw = float(rng.uniform(0.0, 0.5 * math.pi))
        is_box = bool(rng.random() < 0.5)
        # a name per clutter object: same_category_min_distance does not apply between them
        x, y = place(math.sqrt(2.0) * size if is_box else size, f"{CLUTTER_CATEGORY} {k}", clutter_radius)
        prim = Box((x, y, size), (size, size, size), yaw=yaw, include_bottom=False) if is_box else (
            Sphere((x, y, size), size))  # fmt: skip
        objects.append(SceneObject(0, CLUTTER_CATEGORY, prim, albedo))
    return objects


def make_cameras(config: SyntheticSceneConfig) -> List[Camera]:
    """Views on a jittered ring/hemisphere, all looking at the table centre."""
    rng = _rng(config.seed, 1)
    fx = 0.5 * config.width / math.tan(0.5 * math.radians(config.fov_x_deg))
    target = np.zeros(3)
    world_up = np.array([0.0, 0.0, 1.0])
    phase = rng.random(2)
    cameras = []
    for i in range(config.num_views):
        azimuth = 2.0 * math.pi * (i + 0.3 * rng.uniform(-1.0, 1.0)) / config.num_views
        # Low-discrepancy fractions spread elevation and distance evenly over the ring.
        elevation_frac = (phase[0] + i * 0.6180339887498949) % 1.0
        radius_frac = (phase[1] + i * 0.7548776662466927) % 1.0
        e_lo, e_hi = config.elevation_range_deg
        r_lo, r_hi = config.camera_radius_range
        elevation = math.radians(e_lo + elevation_frac * (e_hi - e_lo))
        radius = r_lo + radius_frac * (r_hi - r_lo)
        position = target + radius * np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
        forward = (target - position) / np.linalg.norm(target - position)
        right = np.cross(forward, world_up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -forward, position
        cameras.append(Camera(c2w, fx, fx, 0.5 * config.width, 0.5 * config.height, config.width, config.height))
    return cameras


def camera_rays(camera: Camera, offsets: Sequence[Tuple[float, float]] = ((0.5, 0.5),)) -> Tuple[np.ndarray, ...]:
    """World-space rays of every pixel, one set per sub-pixel offset.

    Follows nerfstudio's convention: pixel (row v, column u) with offset (0.5, 0.5) is its centre; camera-frame
    direction ((u - cx) / fx, -(v - cy) / fy, -1). The direction's camera z is -1, so a hit at ray parameter t has
    camera z depth t.

    Returns:
        origins [S, H*W, 3], directions [S, H*W, 3] (not unit length), S = len(offsets).
    """
    rows, cols = np.meshgrid(np.arange(camera.height), np.arange(camera.width), indexing="ij")
    rot = camera.camera_to_world[:3, :3]
    directions = []
    for du, dv in offsets:
        d_cam = np.stack(
            [
                (cols.ravel() + du - camera.cx) / camera.fx,
                -(rows.ravel() + dv - camera.cy) / camera.fy,
                -np.ones(camera.height * camera.width),
            ],
            axis=-1,
        )
        directions.append(d_cam @ rot.T)
    directions_arr = np.stack(directions)
    origins = np.broadcast_to(camera.camera_to_world[:3, 3], directions_arr.shape).copy()
    return origins, directions_arr


def _cast_chunked(
    primitives: Sequence[Primitive], origins: np.ndarray, directions: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    parts = [
        cast_rays(primitives, origins[s : s + RAY_CHUNK], directions[s : s + RAY_CHUNK])
        for s in range(0, len(origins), RAY_CHUNK)
    ]
    return tuple(np.concatenate(p) for p in zip(*parts))  # type: ignore[return-value]


def shade(
    config: SyntheticSceneConfig,
    objects: Sequence[SceneObject],
    points: np.ndarray,
    normals: np.ndarray,
    object_index: np.ndarray,
) -> np.ndarray:
    """Lambertian colour with ambient term and hard shadows at surface points.

    Args:
        points: surface points [N, 3]. normals: outward unit normals [N, 3].
        object_index: index into objects [N] (>= 0).

    Returns:
        linear RGB [N, 3] in [0, 1].
    """
    albedo = np.asarray([o.albedo for o in objects], dtype=np.float64)[object_index]
    if config.table_checker_size > 0:
        on_table = object_index == 0
        cells = np.floor(points[:, :2] / config.table_checker_size).astype(np.int64)
        alt = on_table & ((cells[:, 0] + cells[:, 1]) % 2 == 1)
        albedo[alt] = config.table_color_alt
    light = np.asarray(config.light_direction, dtype=np.float64)
    light = light / np.linalg.norm(light)
    lambert = np.clip(normals @ light, 0.0, None)
    if config.shadows:
        lit = lambert > 0.0
        if lit.any():
            # Offset along the normal so the shadow ray does not hit its own surface.
            origins = points[lit] + 1e-6 * normals[lit]
            t, _, _ = _cast_chunked([o.primitive for o in objects], origins, np.broadcast_to(light, origins.shape))
            visible = np.ones(len(points), dtype=bool)
            visible[np.flatnonzero(lit)] = ~np.isfinite(t)
            lambert = lambert * visible
    return np.clip(albedo * (config.ambient + (1.0 - config.ambient) * lambert[:, None]), 0.0, 1.0)


@dataclass
class RenderedView:
    """Outputs of one view."""

    rgb: np.ndarray
    """[H, W, 4] uint8 RGBA (alpha 0 on the backdrop), or [H, W, 3] with an opaque backdrop."""
    depth: np.ndarray
    """[H, W] float32 camera z depth, 0 where nothing is hit."""
    instance: np.ndarray
    """[H, W] uint16 instance id of the pixel-centre ray's hit, 0 for table and backdrop."""


def render_view(config: SyntheticSceneConfig, objects: Sequence[SceneObject], camera: Camera) -> RenderedView:
    """Ray cast one view: colour (supersampled), exact depth and instance ids at pixel centres."""
    primitives = [o.primitive for o in objects]
    instance_ids = np.asarray([o.instance_id for o in objects], dtype=np.uint16)
    h, w = camera.height, camera.width

    origins, directions = camera_rays(camera)
    t, index, _ = _cast_chunked(primitives, origins[0], directions[0])
    hit = index >= 0
    depth = np.where(hit, t, 0.0).astype(np.float32).reshape(h, w)
    instance = np.where(hit, instance_ids[np.maximum(index, 0)], 0).astype(np.uint16).reshape(h, w)

    n = config.supersample
    offsets = [((i + 0.5) / n, (j + 0.5) / n) for j in range(n) for i in range(n)]
    origins, directions = camera_rays(camera, offsets)
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    t, index, normals = _cast_chunked(primitives, origins, directions)
    color = np.broadcast_to(np.asarray(config.backdrop_color, dtype=np.float64), origins.shape).copy()
    hit = index >= 0
    if hit.any():
        points = origins[hit] + t[hit, None] * directions[hit]
        color[hit] = shade(config, objects, points, normals[hit], index[hit])
    if config.transparent_backdrop:
        # RGBA: alpha = covered fraction of the pixel, colour = mean over the covering samples (straight alpha,
        # what nerfstudio composites onto its background).
        covered = hit.reshape(n * n, h * w, 1)
        alpha = covered.mean(axis=0)
        color = (color.reshape(n * n, h * w, 3) * covered).sum(axis=0) / np.maximum(covered.sum(axis=0), 1)
        color = np.where(alpha > 0, color, np.asarray(config.backdrop_color)[None])
        color = np.concatenate([color, alpha], axis=-1).reshape(h, w, 4)
    else:
        color = color.reshape(n * n, h * w, 3).mean(axis=0).reshape(h, w, 3)
    rgb = np.round(color * 255.0).astype(np.uint8)
    return RenderedView(rgb=rgb, depth=depth, instance=instance)


def sample_scene_points(
    objects: Sequence[SceneObject], num_points: int, table_fraction: float, rng: np.random.Generator
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface samples: table_fraction of them on the visible table top, the rest over objects by area.

    Returns:
        points [N, 3] float64, outward normals [N, 3], object index [N] int64 (into objects; 0 = table).
    """
    num_table = int(round(num_points * table_fraction))
    object_areas = [o.primitive.area() for o in objects[1:]]
    counts = allocate_counts(num_points - num_table, object_areas)
    points, normals, index = [], [], []
    for i, (obj, count) in enumerate(zip(objects[1:], counts), start=1):
        p, nrm = obj.primitive.sample_surface(int(count), rng)
        points.append(p)
        normals.append(nrm)
        index.append(np.full(len(p), i, dtype=np.int64))
    # Table points under an object are never seen: draw more and drop those inside any object's solid.
    table = objects[0].primitive
    table_points: List[np.ndarray] = []
    remaining = num_table
    while remaining > 0:
        p, _ = table.sample_surface(2 * remaining + 16, rng)
        lifted = p + np.array([0.0, 0.0, 1e-6])
        inside = np.zeros(len(p), dtype=bool)
        for obj in objects[1:]:
            inside |= obj.primitive.contains(lifted)
        p = p[~inside][:remaining]
        table_points.append(p)
        remaining -= len(p)
    if num_table > 0:
        p = np.concatenate(table_points)
        points.insert(0, p)
        normals.insert(0, np.tile([0.0, 0.0, 1.0], (len(p), 1)))
        index.insert(0, np.zeros(len(p), dtype=np.int64))
    return np.concatenate(points), np.concatenate(normals), np.concatenate(index)


def ply_bytes(points: np.ndarray, colors: np.ndarray) -> bytes:
    """Binary little-endian PLY with float x, y, z and uchar red, green, blue (what open3d reads).

    Args:
        points: [N, 3]. colors: [N, 3] uint8.
    """
    vertex = np.empty(
        len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    for k, name in enumerate(("x", "y", "z")):
        vertex[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertex[name] = colors[:, k]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n"
    )
    return header.encode("ascii") + vertex.tobytes()


def _primitive_record(prim: Primitive) -> Dict[str, object]:
    return {"type": type(prim).__name__, **asdict(prim)}


def _write_scene(config: SyntheticSceneConfig, folder: Path) -> None:
    """Write every file of the scene into an existing empty folder (summarize_scene reads it back)."""
    objects = build_layout(config)
    cameras = make_cameras(config)
    (folder / IMAGE_DIR).mkdir()
    (folder / DEPTH_DIR).mkdir()
    (folder / INSTANCE_MAP_DIR).mkdir()

    frames = []
    for i, camera in enumerate(cameras):
        stem = f"frame_{i:05d}"
        view = render_view(config, objects, camera)
        Image.fromarray(view.rgb).save(folder / IMAGE_DIR / f"{stem}.png")
        np.save(folder / DEPTH_DIR / f"{stem}.npy", view.depth)
        save_instance_map(folder / INSTANCE_MAP_DIR / f"{stem}.png", view.instance)
        frames.append({"file_path": f"{IMAGE_DIR}/{stem}.png", "transform_matrix": camera.camera_to_world.tolist()})

    camera0 = cameras[0]
    transforms = {
        "camera_model": "OPENCV",
        "fl_x": camera0.fx,
        "fl_y": camera0.fy,
        "cx": camera0.cx,
        "cy": camera0.cy,
        "w": camera0.width,
        "h": camera0.height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "ply_file_path": SPARSE_PC_FILE,
        "frames": frames,
    }
    (folder / "transforms.json").write_text(json.dumps(transforms, indent=2) + "\n", encoding="utf-8")

    # Sparse points carry the colour the cameras see there (shading and shadows included), like SfM points.
    points, normals, index = sample_scene_points(
        objects, config.num_sparse_points, config.table_point_fraction, _rng(config.seed, 2)
    )
    colors = np.round(shade(config, objects, points, normals, index) * 255.0).astype(np.uint8)
    noisy = points + config.sparse_point_noise * _rng(config.seed, 3).normal(size=points.shape)
    (folder / SPARSE_PC_FILE).write_bytes(ply_bytes(noisy, colors))

    gt_points, _, gt_index = sample_scene_points(
        objects, config.num_gt_points, config.table_point_fraction, _rng(config.seed, 4)
    )
    instance_of_object = np.asarray([o.instance_id for o in objects], dtype=np.int32)
    save_gt_points(folder / GT_POINTS_FILE, gt_points, instance_of_object[gt_index])

    instance_objects = [o for o in objects if o.instance_id > 0]
    categories = list(dict.fromkeys(o.category for o in instance_objects))
    write_instances_json(
        folder / INSTANCES_JSON,
        {o.instance_id: o.category for o in instance_objects},
        categories,
        {o.instance_id: {"shape": CATALOG[o.category].shape, "albedo": list(o.albedo)} for o in instance_objects},
    )
    marker = {
        "generator": "ilov3splat-synthetic",
        "version": 1,
        "config": asdict(config),
        "objects": [
            {
                "instance_id": o.instance_id,
                "category": o.category,
                "albedo": list(o.albedo),
                "primitive": _primitive_record(o.primitive),
            }
            for o in objects
        ],
    }
    (folder / SCENE_MARKER).write_text(json.dumps(marker, indent=2) + "\n", encoding="utf-8")


def generate_scene(config: SyntheticSceneConfig, output_dir: Path, overwrite: bool = False) -> Path:
    """Generate the scene into output_dir atomically (built in a temporary folder beside it, then renamed).

    Args:
        config: scene configuration.
        output_dir: target folder; must not exist or be empty, unless overwrite is set and it holds a scene
            written by this generator (synthetic_scene.json).
        overwrite: replace an existing generated scene.

    Returns:
        output_dir as an absolute path.
    """
    validate_config(config)
    output_dir = Path(output_dir).absolute()
    if output_dir.exists() and not output_dir.is_dir():
        raise SceneExistsError(f"--output-dir {output_dir}: exists and is not a folder; choose another path")
    existing = output_dir.is_dir() and any(output_dir.iterdir())
    if existing and not overwrite:
        raise SceneExistsError(
            f"--output-dir {output_dir}: exists and is not empty; pass --overwrite to replace "
            f"it or choose another folder"
        )
    if existing and not (output_dir / SCENE_MARKER).is_file():
        raise SceneExistsError(
            f"--output-dir {output_dir}: not a generated scene (no {SCENE_MARKER}); refusing to "
            f"replace it even with --overwrite"
        )
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    _clean_stale_temporaries(output_dir)
    # The pid in the name tells a later run whether the folder's writer is gone (killed: its folder is stale).
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{output_dir.name}.tmp-{os.getpid()}-", dir=output_dir.parent))
    try:
        _write_scene(config, tmp_dir)
        os.chmod(tmp_dir, 0o755)  # mkdtemp makes it private
        if output_dir.is_dir():
            old_dir = Path(tempfile.mkdtemp(prefix=f".{output_dir.name}.old-{os.getpid()}-", dir=output_dir.parent))
            os.replace(output_dir, old_dir)  # old_dir is empty, so the rename replaces it
            os.replace(tmp_dir, output_dir)
            shutil.rmtree(old_dir)
        else:
            os.replace(tmp_dir, output_dir)
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    return output_dir


def _clean_stale_temporaries(output_dir: Path) -> None:
    """Remove the temporary folders that a killed generator left beside output_dir (`.NAME.tmp-PID-*`, whose PID is
    gone); a replaced scene it had moved aside (`.NAME.old-PID-*`) is put back when output_dir is missing."""
    for kind in ("tmp", "old"):
        for folder in sorted(output_dir.parent.glob(f".{output_dir.name}.{kind}-*-*")):
            pid = folder.name[len(f".{output_dir.name}.{kind}-") :].split("-", 1)[0]
            if not folder.is_dir() or not pid.isdigit() or process_alive(int(pid)):
                continue
            if kind == "old" and not output_dir.exists():
                os.replace(folder, output_dir)  # killed between the two renames: the old scene comes back
            else:
                shutil.rmtree(folder, ignore_errors=True)


def summarize_scene(scene_dir: Path) -> str:
    """One-line summary of a generated scene: views, size, instances and categories."""
    marker = json.loads((Path(scene_dir) / SCENE_MARKER).read_text(encoding="utf-8"))
    config = marker["config"]
    instances = [o for o in marker["objects"] if o["instance_id"] > 0]
    categories = list(dict.fromkeys(o["category"] for o in instances))
    return (
        f"{config['num_views']} views {config['width']}x{config['height']}, {len(instances)} instances, "
        f"{len(categories)} categories ({', '.join(categories)}) -> {scene_dir}"
    )


@dataclass
class SyntheticSceneCLI:
    """Generate a synthetic table-top scene (nerfstudio format) with exact depth and instance ground truth."""

    output_dir: Path
    """Folder to write the scene to (must not exist or be empty)."""
    overwrite: bool = False
    """Replace an existing scene written by this generator."""
    preset: Literal["demo", "open-backdrop", "clutter"] = "demo"
    """Starting point: the demo's scene, the held-out open-backdrop variant (open_backdrop_scene) or its cluttered
    variant (clutter_scene: ten objects, touching); flags you pass with a value other than the demo default override
    it."""
    scene: SyntheticSceneConfig = field(default_factory=SyntheticSceneConfig)
    """Scene parameters."""


def apply_preset(preset: str, scene: SyntheticSceneConfig) -> SyntheticSceneConfig:
    """`scene` with the preset's values wherever it still has the demo default."""
    if preset == "demo":
        return scene
    base, defaults = PRESETS[preset](scene.seed), SyntheticSceneConfig()
    changed = {
        f.name: getattr(scene, f.name) for f in fields(scene) if getattr(scene, f.name) != getattr(defaults, f.name)
    }
    return replace(base, **changed)


def entrypoint(argv: Optional[Sequence[str]] = None) -> None:
    """Console script ilov3splat-synthetic."""

    def generate(args: SyntheticSceneCLI) -> None:
        path = generate_scene(apply_preset(args.preset, args.scene), args.output_dir, overwrite=args.overwrite)
        print(f"Wrote synthetic scene: {summarize_scene(path)}")

    # OmitArgPrefixes: scene flags read --seed rather than --scene.seed.
    with exit_on_termination_signals():  # a killed (SIGTERM) generator removes its temporary folder
        run_cli(generate, SyntheticSceneCLI, argv, (tyro.conf.OmitArgPrefixes,))


if __name__ == "__main__":
    entrypoint()
