"""Test helpers: a synthetic scene (ilov3splat_ns.synthetic) written in the LERF-OVS and ScanNet layouts.

LERF-OVS: `root/<name>/` with the images, transforms.json, sparse_pc.ply and the semantic cache (no instance GT),
and `root/label/<name>/<stem>.json` with polygons traced from the GT instance maps (one object per connected part
of each instance, so same-category objects are unioned by the reader).

ScanNet (after the `.sens` export): `root/<name>/color/<i>.jpg`, `depth/<i>.png` (uint16 millimetres),
`pose/<i>.txt` (OpenCV camera-to-world), `intrinsic/intrinsic_color.txt`, and the annotation files written from the
scene's GT points: mesh vertices = the points, segments = instances cut in halves along x, the background split into
a "floor" group (x < 0.3) and unannotated vertices (x >= 0.3). The semantic cache is an oracle cache keyed by the
colour images' stems.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np
from PIL import Image

from ilov3splat_ns.formats.ground_truth import load_ground_truth, save_instance_map, write_instances_json
from ilov3splat_ns.formats.lerf_ovs import LerfObject, trace_mask_polygons, write_frame_label
from ilov3splat_ns.formats.scannet import write_scannet_annotations

FLOOR_SPLIT_X = 0.3


def export_lerf_layout(scene: Path, root: Path, name: str, stems: Sequence[str]) -> Tuple[Path, Path]:
    """Copy `scene` without its instance GT to root/name and write LERF-OVS labels for `stems`; returns
    (scene folder, label folder)."""
    gt = load_ground_truth(scene, require_points=False)
    target = root / name
    shutil.copytree(scene, target, ignore=shutil.ignore_patterns("instances", "instances.json", "gt_points.npz",
                                                                 "depths"))  # fmt: skip
    label_dir = root / "label" / name
    for stem in stems:
        instance_map = gt.instance_map(stem)
        objects = []
        for instance_id in gt.instance_ids:
            for polygon in trace_mask_polygons(instance_map == instance_id):
                objects.append(LerfObject(gt.instance_categories[instance_id], polygon))
        height, width = instance_map.shape
        write_frame_label(label_dir / f"{stem}.json", f"{stem}.jpg", width, height, objects)
    return target, label_dir


MESH_STRIDE = 8
"""export_scannet_layout's mesh: every MESH_STRIDE-th ground-truth point."""


def export_scannet_layout(scene: Path, root: Path, name: str = "scene0000_00") -> Tuple[Path, np.ndarray]:
    """Write `scene` in ScanNet's layout at root/name with an oracle cache; returns (folder, expected ids [M]):
    the GT instance id of each mesh vertex, 0 for the floor group, -1 for unannotated vertices."""
    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache

    meta = json.loads((scene / "transforms.json").read_text())
    gt = load_ground_truth(scene)
    target = root / name
    for folder in ("color", "depth", "pose", "intrinsic"):
        (target / folder).mkdir(parents=True)
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]
    np.savetxt(target / "intrinsic" / "intrinsic_color.txt", K, fmt="%.6f")
    np.savetxt(target / "intrinsic" / "intrinsic_depth.txt", K, fmt="%.6f")
    # The oracle cache is built from instance maps named like the colour images, then they are removed: the
    # folder is left as ScanNet ships it (plus the cache).
    staging = {"instances": target / "instances", "depths": target / "depths"}
    for i, frame in enumerate(meta["frames"]):
        stem = Path(frame["file_path"]).stem
        Image.open(scene / frame["file_path"]).convert("RGB").save(target / "color" / f"{i}.jpg", quality=95)
        depth = gt.depth(stem)
        Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(target / "depth" / f"{i}.png")
        pose = np.array(frame["transform_matrix"], dtype=np.float64)
        pose[:3, 1:3] *= -1  # OpenGL (nerfstudio) -> OpenCV (ScanNet) camera axes
        np.savetxt(target / "pose" / f"{i}.txt", pose, fmt="%.8f")
        save_instance_map(staging["instances"] / f"{i}.png", gt.instance_map(stem))
        staging["depths"].mkdir(exist_ok=True)
        np.save(staging["depths"] / f"{i}.npy", depth)
    write_instances_json(target / "instances.json", gt.instance_categories, gt.categories)
    build_oracle_cache(OracleCacheConfig(data=target))
    for path in staging.values():
        shutil.rmtree(path)
    (target / "instances.json").unlink()

    # Every 8th GT point as the mesh (2,500 of 20,000): nerfstudio's ScanNet parser seeds a Gaussian at every mesh
    # vertex, and 20k seeds made the 30-step run several times slower than the same run from 800 seeds.
    points, instance = gt.points[::MESH_STRIDE], gt.point_instance[::MESH_STRIDE]
    x = points[:, 0]
    segment = np.where(instance > 0, instance * 2 + (x > np.median(x)), 0)  # two segments per instance
    segment = np.where((instance == 0) & (x < FLOOR_SPLIT_X), 1, segment)  # floor segment
    segment = np.where((instance == 0) & (x >= FLOOR_SPLIT_X), 0, segment)  # unannotated segment
    # ScanNet's instance id is objectId + 1; the floor group is excluded (background) whatever its id.
    groups: List[Dict] = [{"objectId": max(gt.instance_ids), "label": "floor", "segments": [1]}]
    for instance_id in gt.instance_ids:
        groups.append({"objectId": instance_id - 1, "label": gt.instance_categories[instance_id],
                       "segments": [instance_id * 2, instance_id * 2 + 1]})  # fmt: skip
    colors = np.full((points.shape[0], 3), 160, np.uint8)
    write_scannet_annotations(target, name, points, colors, segment, groups)
    expected = np.where(instance > 0, instance, np.where(x < FLOOR_SPLIT_X, 0, -1)).astype(np.int64)
    return target, expected
