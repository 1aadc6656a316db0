"""Synthetic scene generator: analytic ray casting, determinism, ground truth consistency, nerfstudio loading."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ilov3splat_ns.formats.ground_truth import (
    GroundTruthError,
    GroundTruthFileNotFoundError,
    load_ground_truth,
    load_instance_map,
    save_gt_points,
    save_instance_map,
)
from ilov3splat_ns.synthetic.primitives import Box, Cone, Cylinder, Sphere, TableTop, cast_rays
from ilov3splat_ns.synthetic.scene import (
    SceneExistsError,
    SyntheticSceneConfig,
    SyntheticSceneError,
    build_layout,
    entrypoint,
    generate_scene,
    make_cameras,
)

SMALL = SyntheticSceneConfig(num_views=12, width=80, height=60, num_sparse_points=800, num_gt_points=8000)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate_scene(SMALL, tmp_path_factory.mktemp("synthetic") / "scene")


def _ray(origin, direction):
    return np.asarray([origin], dtype=np.float64), np.asarray([direction], dtype=np.float64)


# ---------------------------------------------------------------------------------------------- ray casting


def test_sphere_ray_through_centre_hits_at_distance_minus_radius():
    sphere = Sphere((0.3, -0.2, 0.5), 0.25)
    origin = np.array([2.3, 1.8, 1.5])
    direction = (np.array(sphere.center) - origin) * 0.37  # non-unit: t is in units of the direction
    t, normal = sphere.intersect(*_ray(origin, direction))
    distance = np.linalg.norm(np.array(sphere.center) - origin)
    assert t[0] * np.linalg.norm(direction) == pytest.approx(distance - 0.25, abs=1e-12)
    np.testing.assert_allclose(normal[0], -direction / np.linalg.norm(direction), atol=1e-12)
    # Pointing away, and passing by at 0.26 > radius: misses.
    assert np.isinf(sphere.intersect(*_ray(origin, -direction))[0][0])
    assert np.isinf(sphere.intersect(*_ray((0.3 + 0.26, -0.2, 3.0), (0.0, 0.0, -1.0)))[0][0])


def test_box_slab_hit_axis_aligned_rotated_and_miss():
    box = Box((1.0, 2.0, 0.5), (0.2, 0.3, 0.4))
    t, normal = box.intersect(*_ray((-4.0, 2.1, 0.6), (1.0, 0.0, 0.0)))
    assert t[0] == pytest.approx(5.0 - 0.2, abs=1e-12)
    np.testing.assert_allclose(normal[0], [-1.0, 0.0, 0.0])
    t, normal = box.intersect(*_ray((1.1, 1.9, 5.0), (0.0, 0.0, -2.0)))
    assert t[0] == pytest.approx((5.0 - 0.9) / 2.0, abs=1e-12)
    np.testing.assert_allclose(normal[0], [0.0, 0.0, 1.0])
    # Parallel to the x slabs but outside the y slab: no hit.
    assert np.isinf(box.intersect(*_ray((-4.0, 2.31, 0.6), (1.0, 0.0, 0.0)))[0][0])
    # A cube turned 45 degrees about z presents its vertical edge at distance h * sqrt(2) from the centre.
    cube = Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1), yaw=math.pi / 4)
    t, _ = cube.intersect(*_ray((-3.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    assert t[0] == pytest.approx(3.0 - 0.1 * math.sqrt(2.0), abs=1e-12)
    # Off the edge line by y: the face is at 45 degrees, so the hit recedes by y.
    t, normal = cube.intersect(*_ray((-3.0, 0.05, 0.0), (1.0, 0.0, 0.0)))
    assert t[0] == pytest.approx(3.0 - 0.1 * math.sqrt(2.0) + 0.05, abs=1e-12)
    np.testing.assert_allclose(normal[0], [-math.sqrt(0.5), math.sqrt(0.5), 0.0], atol=1e-12)


def test_cylinder_side_cap_and_miss():
    cyl = Cylinder((0.5, 0.0, 0.0), 0.1, 0.3)
    t, normal = cyl.intersect(*_ray((-1.5, 0.0, 0.2), (1.0, 0.0, 0.0)))
    assert t[0] == pytest.approx(2.0 - 0.1, abs=1e-12)
    np.testing.assert_allclose(normal[0], [-1.0, 0.0, 0.0], atol=1e-12)
    # Off-axis side hit: x = 0.5 - sqrt(r^2 - y^2).
    t, _ = cyl.intersect(*_ray((-1.5, 0.06, 0.2), (1.0, 0.0, 0.0)))
    assert t[0] == pytest.approx(2.0 - math.sqrt(0.1**2 - 0.06**2), abs=1e-12)
    t, normal = cyl.intersect(*_ray((0.55, 0.02, 2.0), (0.0, 0.0, -1.0)))
    assert t[0] == pytest.approx(2.0 - 0.3, abs=1e-12)
    np.testing.assert_allclose(normal[0], [0.0, 0.0, 1.0])
    # Slanted ray entering through the top cap at (0.5, 0, 0.3) from (0.5 - 1, 0, 1.3).
    t, normal = cyl.intersect(*_ray((-0.5, 0.0, 1.3), (1.0, 0.0, -1.0)))
    assert t[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(normal[0], [0.0, 0.0, 1.0])
    # Horizontal ray above the top: miss.
    assert np.isinf(cyl.intersect(*_ray((-1.5, 0.0, 0.31), (1.0, 0.0, 0.0)))[0][0])


def test_cone_side_base_and_apex_miss():
    cone = Cone((0.0, 0.0, 0.0), 0.2, 0.4)
    # At height z the radius is 0.2 * (1 - z / 0.4); at z = 0.1 it is 0.15.
    t, normal = cone.intersect(*_ray((-1.0, 0.0, 0.1), (1.0, 0.0, 0.0)))
    assert t[0] == pytest.approx(1.0 - 0.15, abs=1e-12)
    slope_normal = np.array([-0.4, 0.0, 0.2]) / math.hypot(0.4, 0.2)
    np.testing.assert_allclose(normal[0], slope_normal, atol=1e-12)
    t, normal = cone.intersect(*_ray((0.05, 0.05, -1.0), (0.0, 0.0, 1.0)))
    assert t[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(normal[0], [0.0, 0.0, -1.0])
    # Straight down the axis from above: hits the apex.
    t, _ = cone.intersect(*_ray((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)))
    assert t[0] == pytest.approx(0.6, abs=1e-9)
    # The mirrored upper nappe of the quadric is not part of the cone.
    assert np.isinf(cone.intersect(*_ray((-1.0, 0.0, 0.5), (1.0, 0.0, 0.0)))[0][0])


def test_table_plane_hit_and_edge_miss():
    table = TableTop(0.0, 0.5)
    t, normal = table.intersect(*_ray((0.2, 0.1, 2.0), (0.1, 0.0, -1.0)))
    assert t[0] == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(normal[0], [0.0, 0.0, 1.0])
    assert np.isinf(table.intersect(*_ray((0.45, 0.1, 2.0), (0.1, 0.0, -1.0)))[0][0])  # lands at x = 0.65


def test_cast_rays_returns_nearest_primitive():
    prims = [Sphere((0.0, 0.0, 0.0), 0.5), Sphere((0.0, 0.0, 2.0), 0.5), TableTop(-1.0, 10.0)]
    origins = np.array([[0.0, 0.0, 5.0], [3.0, 0.0, 5.0], [30.0, 0.0, 5.0]])
    directions = np.array([[0.0, 0.0, -1.0]] * 3)
    t, index, _ = cast_rays(prims, origins, directions)
    np.testing.assert_allclose(t[:2], [2.5, 6.0])
    assert index.tolist() == [1, 2, -1]
    assert np.isinf(t[2])


PRIMITIVES = [
    Sphere((0.1, -0.2, 0.3), 0.2),
    Box((0.0, 0.1, 0.2), (0.1, 0.2, 0.15), yaw=0.4),
    Cylinder((0.1, 0.0, 0.0), 0.12, 0.3),
    Cone((-0.1, 0.1, 0.0), 0.15, 0.35),
]


@pytest.mark.parametrize("prim", PRIMITIVES, ids=lambda p: type(p).__name__)
def test_random_rays_agree_with_inside_test_and_surface_distance(prim):
    """Independent checks of intersect: the hit lies on the surface, the ray is outside the solid before it and
    inside just after it (a missed ray stays outside along its whole sampled length)."""
    rng = np.random.default_rng(1)
    n = 4000
    origins = rng.normal(size=(n, 3))
    origins = 2.0 * origins / np.linalg.norm(origins, axis=-1, keepdims=True)
    targets = rng.uniform(-0.3, 0.4, size=(n, 3))
    directions = targets - origins
    t, _ = prim.intersect(origins, directions)
    hit = np.isfinite(t)
    assert 0.1 * n < hit.sum() < 0.9 * n
    hit_points = origins[hit] + t[hit, None] * directions[hit]
    assert prim.surface_distance(hit_points).max() < 1e-9
    fractions = np.linspace(0.0, 0.999, 50)
    for f in fractions:
        before = origins + (np.where(hit, t, 1.0) * f)[:, None] * directions
        assert not prim.contains(before).any()
    after = origins[hit] + (t[hit] + 1e-4)[:, None] * directions[hit]
    # Grazing rays can leave again within 1e-4; nearly all must be inside.
    assert prim.contains(after).mean() > 0.99


def test_surface_samples_lie_on_surface_and_are_uniform_by_area():
    rng = np.random.default_rng(0)
    for prim in PRIMITIVES + [TableTop(0.0, 0.5)]:
        points, normals = prim.sample_surface(5000, rng)
        assert points.shape == (5000, 3)
        assert prim.surface_distance(points).max() < 1e-12
        np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-12)
    # Cone side: the part above half height has a quarter of the side's area.
    cone = Cone((0.0, 0.0, 0.0), 0.15, 0.35, include_bottom=False)
    points, _ = cone.sample_surface(40000, rng)
    assert (points[:, 2] > 0.175).mean() == pytest.approx(0.25, abs=0.01)
    # Cylinder without bottom: side 2 pi r h against top pi r^2.
    cyl = Cylinder((0.0, 0.0, 0.0), 0.1, 0.3, include_bottom=False)
    points, normals = cyl.sample_surface(10000, rng)
    assert (normals[:, 2] > 0.5).mean() == pytest.approx(0.1 / (0.1 + 2 * 0.3), abs=1e-3)
    assert cyl.area() == pytest.approx(math.pi * 0.01 + 2 * math.pi * 0.1 * 0.3)


# ---------------------------------------------------------------------------------------------- the scene


def _files(folder: Path):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_layout(tmp_path, scene_dir):
    again = generate_scene(SMALL, tmp_path / "again")
    first, second = _files(scene_dir), _files(again)
    assert sorted(first) == sorted(second)
    assert len(first) == 3 * SMALL.num_views + 5
    for name in first:
        assert first[name] == second[name], name

    def anchor(obj):
        return np.asarray(getattr(obj.primitive, "center", None) or obj.primitive.base_center)

    shifts = [
        np.linalg.norm(anchor(a) - anchor(b))
        for a, b in zip(build_layout(SMALL)[1:], build_layout(replace(SMALL, seed=1))[1:])
    ]
    assert min(shifts) > 1e-3
    seed0 = load_ground_truth(generate_scene(TINY, tmp_path / "seed0"))
    seed1 = load_ground_truth(generate_scene(replace(TINY, seed=1), tmp_path / "seed1"))
    assert (seed0.instance_map("frame_00000") != seed1.instance_map("frame_00000")).mean() > 0.01


def test_cameras_look_at_table_centre_and_are_opengl():
    for cam in make_cameras(SMALL):
        c2w = cam.camera_to_world
        np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0)
        p_cam = c2w[:3, :3].T @ (np.zeros(3) - c2w[:3, 3])
        assert p_cam[2] < 0  # in front: the camera looks down -z
        np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-12)  # centre of the image
        assert c2w[2, 1] > 0  # camera y has a positive world-up component
        radius = np.linalg.norm(c2w[:3, 3])
        assert SMALL.camera_radius_range[0] - 1e-9 <= radius <= SMALL.camera_radius_range[1] + 1e-9


def _project(points, c2w, fx, fy, cx, cy):
    """World points -> (column u, row v, camera z depth) with nerfstudio's pixel convention."""
    p_cam = (points - c2w[:3, 3]) @ c2w[:3, :3]
    depth = -p_cam[:, 2]
    return fx * p_cam[:, 0] / depth + cx, cy - fy * p_cam[:, 1] / depth, depth


def test_instance_maps_agree_with_projected_gt_points(scene_dir):
    gt = load_ground_truth(scene_dir)
    meta = json.loads((scene_dir / "transforms.json").read_text())
    agree = {k: 0 for k in gt.instance_ids}
    seen = {k: 0 for k in gt.instance_ids}
    for frame in meta["frames"]:
        stem = Path(frame["file_path"]).stem
        c2w = np.asarray(frame["transform_matrix"])
        labels, depth_map = gt.instance_map(stem), gt.depth(stem)
        u, v, depth = _project(gt.points.astype(np.float64), c2w, meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"])
        inside = (depth > 0) & (u >= 0) & (u < meta["w"]) & (v >= 0) & (v < meta["h"])
        col, row = np.floor(u[inside]).astype(int), np.floor(v[inside]).astype(int)
        # Visible: the pixel-centre depth matches the point's own depth (not occluded, not off a silhouette).
        # Points within a pixel's footprint (~0.02 here) of the table contact are left out: there the pixel
        # centre may hit the table at nearly the same depth.
        visible = (np.abs(depth_map[row, col] - depth[inside]) < 0.01) & (gt.points[inside, 2] > 0.025)
        instance = gt.point_instance[inside][visible]
        label = labels[row[visible], col[visible]]
        for k in gt.instance_ids:
            seen[k] += int((instance == k).sum())
            agree[k] += int(((instance == k) & (label == k)).sum())
    for k in gt.instance_ids:
        assert seen[k] > 200, k
        assert agree[k] / seen[k] > 0.98, (k, agree[k], seen[k])


def test_depth_unprojects_onto_the_labelled_primitive_and_colours_match(scene_dir):
    gt = load_ground_truth(scene_dir)
    objects = build_layout(SMALL)
    assert [o.instance_id for o in objects] == [0] + gt.instance_ids
    meta = json.loads((scene_dir / "transforms.json").read_text())
    hits = 0
    for frame in meta["frames"]:
        stem = Path(frame["file_path"]).stem
        c2w = np.asarray(frame["transform_matrix"])
        depth, labels = gt.depth(stem), gt.instance_map(stem)
        rows, cols = np.nonzero(depth > 0)
        z = depth[rows, cols].astype(np.float64)
        p_cam = np.stack(
            [(cols + 0.5 - meta["cx"]) / meta["fl_x"] * z, -(rows + 0.5 - meta["cy"]) / meta["fl_y"] * z, -z], axis=-1
        )
        points = p_cam @ c2w[:3, :3].T + c2w[:3, 3]
        for obj in objects:
            mine = labels[rows, cols] == obj.instance_id
            # float32 depth: relative error ~6e-8 of ~2 units.
            assert obj.primitive.surface_distance(points[mine]).max() < 1e-5, obj.category
            hits += mine.sum()
        # Backdrop pixels (depth 0) are labelled background.
        assert (labels[depth == 0] == 0).all()
        rgba = np.asarray(Image.open(scene_dir / frame["file_path"])).astype(np.float64)
        assert rgba.shape == (meta["h"], meta["w"], 4)
        # Transparent exactly where no sub-pixel ray hits; the pixel-centre ray of a hit pixel implies coverage.
        assert (rgba[..., 3][depth > 0] > 0).all()
        assert (rgba[..., 3] < 255).sum() > 0 and (rgba[..., 3] == 0).sum() > 0
        rgb = rgba[..., :3]
        # Interior pixels of an object (4-neighbours share its label) have the hue of its albedo.
        padded = np.pad(labels, 1, constant_values=0)
        interior = (
            (padded[1:-1, 1:-1] == padded[:-2, 1:-1])
            & (padded[1:-1, 1:-1] == padded[2:, 1:-1])
            & (padded[1:-1, 1:-1] == padded[1:-1, :-2])
            & (padded[1:-1, 1:-1] == padded[1:-1, 2:])
        )
        for obj in objects[1:]:
            mask = interior & (labels == obj.instance_id)
            if mask.sum() < 4:
                continue
            mean = rgb[mask].mean(axis=0)
            cosine = mean @ np.asarray(obj.albedo) / (np.linalg.norm(mean) * np.linalg.norm(obj.albedo))
            assert cosine > 0.995, (obj.category, mean)
    assert hits > 0.3 * SMALL.num_views * SMALL.width * SMALL.height


def test_two_instances_of_one_category_are_disjoint(scene_dir):
    gt = load_ground_truth(scene_dir)
    duplicated = [c for c in gt.categories if len(gt.instances_of_category(c)) >= 2]
    assert duplicated == ["red ball"]
    a, b = gt.instances_of_category("red ball")
    points_a, points_b = gt.points[gt.point_instance == a], gt.points[gt.point_instance == b]
    assert len(points_a) > 100 and len(points_b) > 100
    gap = np.min(np.linalg.norm(points_a[:, None, :] - points_b[None, ::7, :], axis=-1))
    assert gap > 0.05
    # Both appear in most views.
    stems = sorted(gt.instance_map_paths)
    both = sum(((gt.instance_map(s) == a).any() and (gt.instance_map(s) == b).any()) for s in stems)
    assert both >= 0.75 * len(stems)


def test_gt_points_lie_on_their_primitives(scene_dir):
    gt = load_ground_truth(scene_dir)
    assert gt.points.dtype == np.float32 and gt.point_instance.dtype == np.int32
    assert len(gt.points) == SMALL.num_gt_points
    assert (gt.point_instance == 0).mean() == pytest.approx(SMALL.table_point_fraction, abs=1e-3)
    for obj in build_layout(SMALL):
        mine = gt.points[gt.point_instance == obj.instance_id].astype(np.float64)
        assert obj.primitive.surface_distance(mine).max() < 1e-6


def test_nerfstudio_dataparser_loads_scene(scene_dir):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    outputs = NerfstudioDataParserConfig(data=scene_dir, load_3D_points=True).setup().get_dataparser_outputs("train")
    assert len(outputs.image_filenames) == math.ceil(0.9 * SMALL.num_views)
    assert outputs.metadata["points3D_xyz"].shape == (SMALL.num_sparse_points, 3)
    # nerfstudio re-orients and scales the world; our poses and points must map through the same transform.
    meta = json.loads((scene_dir / "transforms.json").read_text())
    poses = {Path(f["file_path"]).stem: np.asarray(f["transform_matrix"]) for f in meta["frames"]}
    transform = outputs.dataparser_transform.double().numpy()
    scale = outputs.dataparser_scale
    for filename, c2w_ns in zip(outputs.image_filenames, outputs.cameras.camera_to_worlds.double().numpy()):
        expected = transform @ poses[Path(filename).stem]
        expected[:, 3] *= scale
        np.testing.assert_allclose(c2w_ns, expected, atol=1e-5)
    assert float(outputs.cameras.fx[0]) == pytest.approx(meta["fl_x"], rel=1e-6)
    assert int(outputs.cameras.width[0]) == SMALL.width and int(outputs.cameras.height[0]) == SMALL.height
    raw = np.fromfile(scene_dir / "sparse_pc.ply", dtype=np.uint8)
    header_end = bytes(raw[:400]).index(b"end_header\n") + len(b"end_header\n")
    vertex = np.frombuffer(raw[header_end:].tobytes(), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    expected_points = (np.c_[vertex["xyz"], np.ones(len(vertex))] @ transform.T) * scale
    np.testing.assert_allclose(outputs.metadata["points3D_xyz"].numpy(), expected_points, atol=1e-5)
    np.testing.assert_array_equal(outputs.metadata["points3D_rgb"].numpy(), vertex["rgb"])


# ---------------------------------------------------------------------------------------------- ground truth io


def test_instance_map_uint16_round_trip(tmp_path):
    ids = np.array([[0, 1, 255], [256, 1000, 65535]], dtype=np.uint16)
    save_instance_map(tmp_path / "m.png", ids)
    back = load_instance_map(tmp_path / "m.png")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, ids)


def test_load_ground_truth_reads_what_was_written(scene_dir):
    gt = load_ground_truth(scene_dir)
    assert gt.categories == ["red ball", "blue box", "green cylinder", "yellow cone"]
    assert gt.instance_categories == {
        1: "red ball",
        2: "blue box",
        3: "green cylinder",
        4: "red ball",
        5: "yellow cone",
    }
    assert sorted(gt.instance_map_paths) == [f"frame_{i:05d}" for i in range(SMALL.num_views)]
    assert gt.instance_map("frame_00000").shape == (SMALL.height, SMALL.width)
    assert gt.depth("frame_00000").dtype == np.float32
    with pytest.raises(GroundTruthFileNotFoundError, match="frame_99999"):
        gt.instance_map("frame_99999")


def _corrupt_copy(scene_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "bad"
    shutil.copytree(scene_dir, target)
    return target


def _edit_json(path: Path, edit) -> None:
    document = json.loads(path.read_text())
    edit(document)
    path.write_text(json.dumps(document))


@pytest.mark.parametrize(
    "case, error, pattern",
    [
        ("missing_instances_json", GroundTruthFileNotFoundError, r"instances\.json: not found"),
        ("missing_points", GroundTruthFileNotFoundError, r"gt_points\.npz: not found"),
        ("float64_points", GroundTruthError, r"gt_points\.npz: 'points' must be float32"),
        ("unknown_point_id", GroundTruthError, r"gt_points\.npz: instance ids \[9\] are not in instances\.json"),
        ("unknown_map_id", GroundTruthError, r"frame_00003\.png: instance ids \[7\] are not in instances\.json"),
        ("rgb_map", GroundTruthError, r"frame_00002\.png: instance map must be a single-channel"),
        ("wrong_size_map", GroundTruthError, r"frame_00001\.png: size \(10, 10\)"),
        ("unknown_category", GroundTruthError, r"instances\.json: instance 2 has category 'mug'"),
        ("bad_id", GroundTruthError, r"instances\.json: instance id '0'"),
        ("bad_version", GroundTruthError, r"instances\.json: unsupported version 7"),
    ],
)
def test_bad_ground_truth_is_rejected_with_file_named(scene_dir, tmp_path, case, error, pattern):
    bad = _corrupt_copy(scene_dir, tmp_path)
    gt = load_ground_truth(bad)
    if case == "missing_instances_json":
        (bad / "instances.json").unlink()
    elif case == "missing_points":
        (bad / "gt_points.npz").unlink()
    elif case == "float64_points":
        np.savez(bad / "gt_points.npz", points=gt.points.astype(np.float64), instance=gt.point_instance)
    elif case == "unknown_point_id":
        instance = gt.point_instance.copy()
        instance[0] = 9
        save_gt_points(bad / "gt_points.npz", gt.points, instance)
    elif case == "unknown_map_id":
        labels = gt.instance_map("frame_00003")
        labels[0, 0] = 7
        save_instance_map(bad / "instances" / "frame_00003.png", labels)
    elif case == "rgb_map":
        Image.new("RGB", (SMALL.width, SMALL.height)).save(bad / "instances" / "frame_00002.png")
    elif case == "wrong_size_map":
        save_instance_map(bad / "instances" / "frame_00001.png", np.zeros((10, 10), dtype=np.uint16))
    elif case == "unknown_category":
        _edit_json(bad / "instances.json", lambda d: d["instances"]["2"].update(category="mug"))
    elif case == "bad_id":
        _edit_json(bad / "instances.json", lambda d: d["instances"].update({"0": {"category": "red ball"}}))
    elif case == "bad_version":
        _edit_json(bad / "instances.json", lambda d: d.update(version=7))
    with pytest.raises(error, match=pattern) as info:
        load_ground_truth(bad)
    assert "\n" not in str(info.value)
    assert str(bad) in str(info.value)


# ---------------------------------------------------------------------------------------------- output folder, CLI


TINY = SyntheticSceneConfig(num_views=3, width=16, height=12, num_sparse_points=50, num_gt_points=100)


def test_refuses_non_empty_folder_and_overwrites_only_generated_scenes(tmp_path):
    target = tmp_path / "scene"
    generate_scene(TINY, target)
    with pytest.raises(SceneExistsError, match="--overwrite"):
        generate_scene(TINY, target)
    generate_scene(replace(TINY, num_views=4), target, overwrite=True)
    assert len(list((target / "images").iterdir())) == 4
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    with pytest.raises(SceneExistsError, match="not a generated scene"):
        generate_scene(TINY, foreign, overwrite=True)
    assert (foreign / "keep.txt").read_text() == "mine"
    # No temporary folders are left beside the targets.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["foreign", "scene"]
    empty = tmp_path / "empty"
    empty.mkdir()
    generate_scene(TINY, empty)
    assert (empty / "transforms.json").is_file()


def test_bad_config_names_the_flag(tmp_path):
    with pytest.raises(SyntheticSceneError, match="--num-views"):
        generate_scene(replace(TINY, num_views=0), tmp_path / "x")
    with pytest.raises(SyntheticSceneError, match="--categories: unknown \\['teapot'\\]"):
        generate_scene(replace(TINY, categories=("teapot",)), tmp_path / "x")
    with pytest.raises(SyntheticSceneError, match="could not place"):
        build_layout(replace(TINY, categories=("blue box",) * 30))
    assert not (tmp_path / "x").exists()


def test_default_config_fits_the_brief():
    config = SyntheticSceneConfig()
    assert (config.width, config.height) == (128, 96)
    assert math.ceil(0.9 * config.num_views) >= 10
    assert len(set(config.categories)) < len(config.categories)  # a repeated category


def test_cli_writes_scene_and_rejects_bad_input(tmp_path, capsys):
    target = tmp_path / "cli"
    entrypoint(
        [
            "--output-dir",
            str(target),
            "--num-views",
            "3",
            "--width",
            "16",
            "--height",
            "12",
            "--num-sparse-points",
            "50",
            "--num-gt-points",
            "100",
            "--seed",
            "5",
        ]
    )
    out = capsys.readouterr().out.strip()
    assert out.count("\n") == 0
    assert "3 views 16x12, 5 instances, 4 categories" in out and str(target) in out
    assert json.loads((target / "synthetic_scene.json").read_text())["config"]["seed"] == 5
    with pytest.raises(SystemExit) as info:
        entrypoint(["--output-dir", str(target), "--num-views", "3"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--overwrite" in err
    with pytest.raises(SystemExit) as info:
        entrypoint(["--output-dir", str(target), "--no-such-flag", "1"])
    assert info.value.code != 0
