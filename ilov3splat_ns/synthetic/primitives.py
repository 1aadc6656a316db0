"""Analytic primitives for the synthetic table-top scene: ray casting, surface sampling and surface distance.

Everything is numpy float64 and batched over rays / points. World frame: z up, the table top is the plane
z = ``height`` of :class:`TableTop`. Ray directions need not be unit length: hit distances ``t`` are in units of
the direction vector, so with camera-frame directions whose z component is -1 the returned ``t`` is exactly the
camera z depth.

Each primitive provides
    intersect(origins [N, 3], directions [N, 3]) -> (t [N], normals [N, 3])   t = inf where the ray misses
    surface_distance(points [N, 3]) -> [N]                                   unsigned distance to the surface
    contains(points [N, 3]) -> [N] bool                                      inside the solid (not for TableTop)
    sample_surface(num_points, rng) -> (points [n, 3], normals [n, 3])        uniform by area
    area() -> float
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Sequence, Tuple, Union

import numpy as np

T_MIN = 1e-9
"""Hits closer than this (in units of the ray direction) are ignored, so shadow rays do not hit their origin."""


def _solve_quadratic(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Both real roots (t0 <= t1) of a t^2 + b t + c = 0, NaN where there are none. Degenerate a ~ 0 gives the
    linear root twice (the cone's side when the ray is parallel to its slope)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = b * b - 4.0 * a * c
        sqrt_disc = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
        # Numerically stable form: q = -(b + sign(b) sqrt(disc)) / 2, roots q/a and c/q.
        q = -0.5 * (b + np.copysign(sqrt_disc, b))
        r0 = q / a
        r1 = c / q
        linear = np.abs(a) < 1e-12 * np.maximum(1.0, np.abs(b))
        lin_root = -c / b
        r0 = np.where(linear, lin_root, r0)
        r1 = np.where(linear, lin_root, r1)
        t0 = np.fmin(r0, r1)
        t1 = np.fmax(r0, r1)
    return t0, t1


def _first_valid(candidates: Sequence[Tuple[np.ndarray, np.ndarray]], n: int) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest candidate hit with t > T_MIN. candidates: list of (t [N] with NaN/inf = invalid, normals [N, 3])."""
    t_best = np.full(n, np.inf)
    n_best = np.zeros((n, 3))
    for t, normals in candidates:
        valid = np.isfinite(t) & (t > T_MIN) & (t < t_best)
        t_best = np.where(valid, t, t_best)
        n_best = np.where(valid[:, None], normals, n_best)
    return t_best, n_best


def _segment_distance_2d(p: np.ndarray, a: Tuple[float, float], b: Tuple[float, float]) -> np.ndarray:
    """Distance from 2D points p [N, 2] to the segment a-b."""
    a_arr = np.asarray(a, dtype=np.float64)
    ab = np.asarray(b, dtype=np.float64) - a_arr
    ap = p - a_arr
    s = np.clip((ap @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(ap - s[:, None] * ab, axis=-1)


def allocate_counts(num_points: int, weights: Sequence[float]) -> List[int]:
    """Split num_points into integer counts proportional to weights that sum exactly to num_points."""
    w = np.asarray(weights, dtype=np.float64)
    if num_points <= 0 or w.sum() <= 0:
        return [0] * len(w)
    exact = num_points * w / w.sum()
    counts = np.floor(exact).astype(np.int64)
    remainder = num_points - int(counts.sum())
    # Largest remainder first; ties broken by index so the split is deterministic.
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[:remainder]] += 1
    return [int(c) for c in counts]


def _meridian(points: np.ndarray, base_center) -> np.ndarray:
    """(radial distance from the z axis through base_center, height above it) [N, 2] of solids of revolution."""
    p = points - np.asarray(base_center)
    return np.stack([np.hypot(p[:, 0], p[:, 1]), p[:, 2]], axis=-1)


def _disk_hit(o: np.ndarray, d: np.ndarray, z: float, radius: float, normal_z: float) -> Tuple[np.ndarray, np.ndarray]:
    """Ray parameter [n] (NaN on a miss) and normals [n, 3] (0, 0, normal_z) of rays o + t d [n, 3] against the
    horizontal disk of the given radius centred on the z axis at height z (callers silence numpy's errors)."""
    t = (z - o[:, 2]) / d[:, 2]
    p = o + np.nan_to_num(t, posinf=0.0, neginf=0.0)[:, None] * d
    t = np.where(p[:, 0] ** 2 + p[:, 1] ** 2 <= radius**2, t, np.nan)
    return t, np.tile([0.0, 0.0, normal_z], (len(o), 1))


def _disk_cap(num: int, rng: np.random.Generator, radius: float, z: float, up: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Uniform points [num, 3] on the horizontal disk of the given radius at height z (relative to the solid's
    base centre), and their normals [num, 3] (+z when ``up``, else -z)."""
    rho = radius * np.sqrt(rng.random(num))
    phi = 2.0 * math.pi * rng.random(num)
    points = np.stack([rho * np.cos(phi), rho * np.sin(phi), np.full(num, z)], axis=-1)
    return points, np.tile([0.0, 0.0, 1.0 if up else -1.0], (num, 1))


@dataclass(frozen=True)
class Sphere:
    """Sphere with centre (x, y, z) and radius."""

    center: Tuple[float, float, float]
    radius: float

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        oc = origins - np.asarray(self.center)
        a = np.einsum("ij,ij->i", directions, directions)
        b = 2.0 * np.einsum("ij,ij->i", oc, directions)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius**2
        t0, t1 = _solve_quadratic(a, b, c)
        t, _ = _first_valid([(t0, np.zeros_like(origins)), (t1, np.zeros_like(origins))], len(origins))
        with np.errstate(invalid="ignore"):
            normals = (origins + np.where(np.isfinite(t), t, 0.0)[:, None] * directions - self.center) / self.radius
        return t, normals

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        return np.abs(np.linalg.norm(points - np.asarray(self.center), axis=-1) - self.radius)

    def contains(self, points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points - np.asarray(self.center), axis=-1) < self.radius

    def area(self) -> float:
        return 4.0 * math.pi * self.radius**2

    def sample_surface(self, num_points: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        normals = rng.normal(size=(num_points, 3))
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
        return np.asarray(self.center) + self.radius * normals, normals


@dataclass(frozen=True)
class Box:
    """Box with centre, half extents along its local axes and a rotation ``yaw`` (radians) about world z."""

    center: Tuple[float, float, float]
    half_extents: Tuple[float, float, float]
    yaw: float = 0.0
    include_bottom: bool = True
    """Whether sample_surface covers the bottom face (off for a box resting on the table: it is never seen)."""

    def _rotation(self) -> np.ndarray:
        """Local-to-world rotation [3, 3]."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _to_local(self, points: np.ndarray) -> np.ndarray:
        # Row vectors: p_local = R^T (p - c)  <=>  (p - c) @ R.
        return (points - np.asarray(self.center)) @ self._rotation()

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        rot = self._rotation()
        o = self._to_local(origins)
        d = directions @ rot
        h = np.asarray(self.half_extents)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t_lo = (-h - o) * inv
            t_hi = (h - o) * inv
        t_enter_axis = np.fmin(t_lo, t_hi)
        t_exit_axis = np.fmax(t_lo, t_hi)
        # A ray parallel to a slab is inside it for all t or for none.
        parallel = d == 0.0
        inside_slab = np.abs(o) <= h
        t_enter_axis = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), t_enter_axis)
        t_exit_axis = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), t_exit_axis)
        enter_axis = np.argmax(t_enter_axis, axis=-1)
        exit_axis = np.argmin(t_exit_axis, axis=-1)
        t_enter = np.take_along_axis(t_enter_axis, enter_axis[:, None], -1)[:, 0]
        t_exit = np.take_along_axis(t_exit_axis, exit_axis[:, None], -1)[:, 0]
        hit = (t_enter <= t_exit) & (t_exit > T_MIN)
        from_outside = t_enter > T_MIN
        t = np.where(hit, np.where(from_outside, t_enter, t_exit), np.inf)
        axis = np.where(from_outside, enter_axis, exit_axis)
        rows = np.arange(len(origins))
        # Entering: normal opposes the ray along the hit axis; leaving: normal along the ray.
        sign = -np.sign(d[rows, axis]) * np.where(from_outside, 1.0, -1.0)
        normals_local = np.zeros_like(o)
        normals_local[rows, axis] = sign
        return t, normals_local @ rot.T

    def _sdf(self, points: np.ndarray) -> np.ndarray:
        q = np.abs(self._to_local(points)) - np.asarray(self.half_extents)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return outside + inside

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        return np.abs(self._sdf(points))

    def contains(self, points: np.ndarray) -> np.ndarray:
        return self._sdf(points) < 0.0

    def _faces(self) -> List[Tuple[int, float, float]]:
        """(axis, sign, area) of the faces sample_surface covers."""
        hx, hy, hz = self.half_extents
        areas = [4 * hy * hz, 4 * hx * hz, 4 * hx * hy]
        faces = []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                if axis == 2 and sign < 0 and not self.include_bottom:
                    continue
                faces.append((axis, sign, areas[axis]))
        return faces

    def area(self) -> float:
        return float(sum(f[2] for f in self._faces()))

    def sample_surface(self, num_points: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        faces = self._faces()
        counts = allocate_counts(num_points, [f[2] for f in faces])
        h = np.asarray(self.half_extents)
        points, normals = [], []
        for (axis, sign, _), count in zip(faces, counts):
            p = (rng.random((count, 3)) * 2.0 - 1.0) * h
            p[:, axis] = sign * h[axis]
            n = np.zeros((count, 3))
            n[:, axis] = sign
            points.append(p)
            normals.append(n)
        rot = self._rotation()
        return np.concatenate(points) @ rot.T + np.asarray(self.center), np.concatenate(normals) @ rot.T


class _SurfaceOfParts:
    """Area and surface sampling of a solid made of named parts (side, caps): subclasses give ``_parts()``, the
    (name, area) of each, and ``_sample_part(name, count, rng)``, world points [count, 3] and normals on one."""

    def _parts(self) -> List[Tuple[str, float]]:
        raise NotImplementedError

    def _sample_part(self, name: str, count: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def area(self) -> float:
        return float(sum(part_area for _, part_area in self._parts()))

    def sample_surface(self, num_points: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        """Points spread over the parts in proportion to their areas, uniform on each."""
        parts = self._parts()
        counts = allocate_counts(num_points, [part_area for _, part_area in parts])
        samples = [self._sample_part(name, count, rng) for (name, _), count in zip(parts, counts)]
        return np.concatenate([p for p, _ in samples]), np.concatenate([n for _, n in samples])


@dataclass(frozen=True)
class Cylinder(_SurfaceOfParts):
    """Capped cylinder with a vertical axis: base centre (x, y, z_bottom), radius and height."""

    base_center: Tuple[float, float, float]
    radius: float
    height: float
    include_bottom: bool = True
    """Whether sample_surface covers the bottom cap (off for a cylinder standing on the table)."""

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        o = origins - np.asarray(self.base_center)
        d = directions
        n = len(origins)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1])
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - self.radius**2
        with np.errstate(invalid="ignore", divide="ignore"):
            # Vertical rays never cross the side (a = 0): leave them to the caps.
            a_safe = np.where(a > 0.0, a, np.nan)
            t0, t1 = _solve_quadratic(a_safe, b, c)
            candidates = []
            for t_side in (t0, t1):
                z = o[:, 2] + t_side * d[:, 2]
                t_side = np.where((z >= 0.0) & (z <= self.height), t_side, np.nan)
                p = o + np.nan_to_num(t_side)[:, None] * d
                side_normals = np.stack([p[:, 0], p[:, 1], np.zeros(n)], axis=-1) / self.radius
                candidates.append((t_side, side_normals))
            for z_cap, normal_z in ((self.height, 1.0), (0.0, -1.0)):
                candidates.append(_disk_hit(o, d, z_cap, self.radius, normal_z))
        return _first_valid(candidates, n)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        # A solid of revolution: the distance to its surface is the 2D distance to the outline in the meridian plane.
        m = _meridian(points, self.base_center)
        r, h = self.radius, self.height
        return np.minimum.reduce(
            [
                _segment_distance_2d(m, (0.0, 0.0), (r, 0.0)),
                _segment_distance_2d(m, (r, 0.0), (r, h)),
                _segment_distance_2d(m, (r, h), (0.0, h)),
            ]
        )

    def contains(self, points: np.ndarray) -> np.ndarray:
        m = _meridian(points, self.base_center)
        return (m[:, 0] < self.radius) & (m[:, 1] > 0.0) & (m[:, 1] < self.height)

    def _parts(self) -> List[Tuple[str, float]]:
        cap = math.pi * self.radius**2
        parts = [("side", 2.0 * math.pi * self.radius * self.height), ("top", cap)]
        if self.include_bottom:
            parts.append(("bottom", cap))
        return parts

    def _sample_part(self, name: str, count: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        if name == "side":
            phi = 2.0 * math.pi * rng.random(count)
            z = self.height * rng.random(count)
            nrm = np.stack([np.cos(phi), np.sin(phi), np.zeros(count)], axis=-1)
            p = np.concatenate([self.radius * nrm[:, :2], z[:, None]], axis=-1)
        else:
            top = name == "top"
            p, nrm = _disk_cap(count, rng, self.radius, self.height if top else 0.0, up=top)
        return p + np.asarray(self.base_center), nrm


@dataclass(frozen=True)
class Cone(_SurfaceOfParts):
    """Upright capped cone: base centre (x, y, z_bottom), base radius and height (apex above the base centre)."""

    base_center: Tuple[float, float, float]
    radius: float
    height: float
    include_bottom: bool = True
    """Whether sample_surface covers the base disk (off for a cone standing on the table)."""

    def _apex(self) -> np.ndarray:
        return np.asarray(self.base_center) + np.array([0.0, 0.0, self.height])

    def _side_normals(self, p_apex: np.ndarray) -> np.ndarray:
        """Outward side normals at points given relative to the apex [N, 3]: (h u_radial, R) / |(h, R)|."""
        rho = np.hypot(p_apex[:, 0], p_apex[:, 1])
        rho_safe = np.where(rho > 0.0, rho, 1.0)
        ux, uy = p_apex[:, 0] / rho_safe, p_apex[:, 1] / rho_safe
        norm = math.hypot(self.height, self.radius)
        return np.stack([ux * self.height, uy * self.height, np.full(len(p_apex), self.radius)], axis=-1) / norm

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        o = origins - self._apex()
        d = directions
        n = len(origins)
        k2 = (self.radius / self.height) ** 2
        # x^2 + y^2 = k^2 z^2 relative to the apex; the z in [-h, 0] check drops the upper nappe.
        a = d[:, 0] ** 2 + d[:, 1] ** 2 - k2 * d[:, 2] ** 2
        b = 2.0 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1] - k2 * o[:, 2] * d[:, 2])
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - k2 * o[:, 2] ** 2
        t0, t1 = _solve_quadratic(a, b, c)
        candidates = []
        with np.errstate(invalid="ignore", divide="ignore"):
            for t_side in (t0, t1):
                z = o[:, 2] + t_side * d[:, 2]
                t_side = np.where((z >= -self.height) & (z <= 0.0), t_side, np.nan)
                p = o + np.nan_to_num(t_side)[:, None] * d
                candidates.append((t_side, self._side_normals(p)))
            candidates.append(_disk_hit(o, d, -self.height, self.radius, -1.0))
        return _first_valid(candidates, n)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        m = _meridian(points, self.base_center)
        r, h = self.radius, self.height
        return np.minimum(_segment_distance_2d(m, (0.0, 0.0), (r, 0.0)), _segment_distance_2d(m, (r, 0.0), (0.0, h)))

    def contains(self, points: np.ndarray) -> np.ndarray:
        m = _meridian(points, self.base_center)
        return (m[:, 1] > 0.0) & (m[:, 1] < self.height) & (m[:, 0] < self.radius * (1.0 - m[:, 1] / self.height))

    def _parts(self) -> List[Tuple[str, float]]:
        parts = [("side", math.pi * self.radius * math.hypot(self.radius, self.height))]
        if self.include_bottom:
            parts.append(("bottom", math.pi * self.radius**2))
        return parts

    def _sample_part(self, name: str, count: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        if name == "side":
            # Area element grows linearly with the distance from the apex: s = sqrt(u) is uniform by area.
            s = np.sqrt(rng.random(count))
            phi = 2.0 * math.pi * rng.random(count)
            p_apex = np.stack([s * self.radius * np.cos(phi), s * self.radius * np.sin(phi), -s * self.height], axis=-1)
            return p_apex + self._apex(), self._side_normals(p_apex)
        p, nrm = _disk_cap(count, rng, self.radius, 0.0, up=False)
        return p + np.asarray(self.base_center), nrm


@dataclass(frozen=True)
class TableTop:
    """Square horizontal table top: the plane z = height, limited to |x|, |y| <= half_size. Seen from above."""

    height: float
    half_size: float

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.height - origins[:, 2]) / directions[:, 2]
            p = origins + np.nan_to_num(t, posinf=0.0, neginf=0.0)[:, None] * directions
        inside = (np.abs(p[:, 0]) <= self.half_size) & (np.abs(p[:, 1]) <= self.half_size)
        t = np.where(inside & np.isfinite(t) & (t > T_MIN), t, np.inf)
        # A thin plane: the normal faces the side the ray comes from.
        normals = np.zeros_like(origins)
        normals[:, 2] = np.where(directions[:, 2] <= 0.0, 1.0, -1.0)
        return t, normals

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        out_x = np.maximum(np.abs(points[:, 0]) - self.half_size, 0.0)
        out_y = np.maximum(np.abs(points[:, 1]) - self.half_size, 0.0)
        return np.sqrt(out_x**2 + out_y**2 + (points[:, 2] - self.height) ** 2)

    def contains(self, points: np.ndarray) -> np.ndarray:
        return np.zeros(len(points), dtype=bool)

    def area(self) -> float:
        return 4.0 * self.half_size**2

    def sample_surface(self, num_points: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
        xy = (rng.random((num_points, 2)) * 2.0 - 1.0) * self.half_size
        points = np.concatenate([xy, np.full((num_points, 1), self.height)], axis=-1)
        return points, np.tile([0.0, 0.0, 1.0], (num_points, 1))


Primitive = Union[Sphere, Box, Cylinder, Cone, TableTop]


def cast_rays(
    primitives: Sequence[Primitive], origins: np.ndarray, directions: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of each ray among the primitives.

    Args:
        primitives: the scene's primitives.
        origins: ray origins [N, 3].
        directions: ray directions [N, 3], any non-zero length.

    Returns:
        t [N] (inf on a miss), index of the hit primitive [N] int64 (-1 on a miss), outward normals [N, 3].
    """
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    n = len(origins)
    t_best = np.full(n, np.inf)
    index = np.full(n, -1, dtype=np.int64)
    normals = np.zeros((n, 3))
    for i, prim in enumerate(primitives):
        t, nrm = prim.intersect(origins, directions)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        index = np.where(closer, i, index)
        normals = np.where(closer[:, None], nrm, normals)
    return t_best, index, normals
