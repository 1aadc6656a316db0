"""LERF-OVS labels and ScanNet annotations: the real figurines label, polygon filling, synthetic exports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scene_layouts import MESH_STRIDE, export_lerf_layout, export_scannet_layout

from ilov3splat_ns.evaluation.metrics import mask_iou
from ilov3splat_ns.formats.ground_truth import load_ground_truth
from ilov3splat_ns.formats.lerf_ovs import (
    LerfLabelError,
    fill_polygon,
    find_label_dir,
    load_lerf_labels,
    match_labelled_frames,
    polygon_area,
    read_frame_label,
    trace_mask_polygons,
)
from ilov3splat_ns.formats.scannet import ScanNetError, load_scannet_annotations, read_ply_vertices

FIGURINES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "lerf_ovs" / "figurines"
FIGURINES_LABEL = FIGURINES / "frame_00041.json"
if not FIGURINES_LABEL.is_file():  # worktrees outside the project folder: the shared folder's absolute path
    FIGURINES_LABEL = Path("/work/shared/fixtures/lerf_ovs/figurines/frame_00041.json")


def test_real_figurines_label_fills_to_the_annotators_area() -> None:
    frame = read_frame_label(FIGURINES_LABEL)
    assert (frame.image_name, frame.width, frame.height, frame.stem) == ("frame_00041.jpg", 986, 728, "frame_00041")
    assert len(frame.objects) == 17 and len(frame.categories) == 17
    worst = 0.0
    for obj in frame.objects:
        filled = int(fill_polygon(obj.polygon, frame.height, frame.width).sum())
        error = abs(filled - obj.area) / obj.area
        print(
            f"{obj.category:22s} area {obj.area:9.1f} filled {filled:6d} ({100 * (filled - obj.area) / obj.area:+.2f}%)"
        )
        assert polygon_area(obj.polygon) == pytest.approx(obj.area, rel=1e-6)  # `area` is the shoelace area
        assert error < 0.01, obj.category  # every object within 1% (measured: all within 0.45%)
        worst = max(worst, error)
    assert worst > 0.0  # a fill, not the shoelace formula
    masks = frame.category_masks()
    assert set(masks) == set(frame.categories) and masks["red toy chair"].shape == (728, 986)


def test_fill_polygon_pixel_centre_rule() -> None:
    # A rectangle with corners on pixel edges fills exactly its pixels.
    rect = np.array([[1, 1], [4, 1], [4, 3], [1, 3]], float)
    expected = np.zeros((5, 6), bool)
    expected[1:3, 1:4] = True
    np.testing.assert_array_equal(fill_polygon(rect, 5, 6), expected)
    # Two rectangles sharing an edge through pixel centres (x = 2.5): each centre is claimed exactly once.
    left = np.array([[0, 0], [2.5, 0], [2.5, 4], [0, 4]], float)
    right = np.array([[2.5, 0], [6, 0], [6, 4], [2.5, 4]], float)
    a, b = fill_polygon(left, 4, 6), fill_polygon(right, 4, 6)
    assert not (a & b).any() and (a | b).all() and b[:, 2].all() and not a[:, 2].any()  # left edge: inside
    # A right triangle of legs 40: centres (i + 0.5, j + 0.5) with i + j + 1 < 40 (strictly inside) plus the
    # diagonal's half-open share; area 800 vs count.
    tri = np.array([[0, 0], [40, 0], [0, 40]], float)
    count = int(fill_polygon(tri, 50, 50).sum())
    assert abs(count - 800) <= 40 and count == 780  # 40·39/2 centres strictly inside; on-edge centres excluded
    # Self-intersecting bow tie (even-odd), vertices outside the image, degenerate polygons.
    bow = np.array([[0, 0], [10, 10], [10, 0], [0, 10]], float)
    assert fill_polygon(bow, 10, 10).sum() == pytest.approx(50, abs=10)
    assert fill_polygon(np.array([[-5, -5], [20, -5], [20, 20], [-5, 20]], float), 4, 3).all()
    assert not fill_polygon(np.array([[0, 0], [5, 5]], float), 8, 8).any()


def test_bad_label_files(tmp_path: Path) -> None:
    (tmp_path / "frame_00001.json").write_text(json.dumps({"objects": []}))
    with pytest.raises(LerfLabelError, match="frame_00001.json: expected info"):
        load_lerf_labels(tmp_path)
    (tmp_path / "frame_00001.json").write_text(json.dumps(
        {"info": {"name": "frame_00001.jpg", "width": 8, "height": 8},
         "objects": [{"category": "mug", "segmentation": [[0, 0], [1, 1]]}]}))  # fmt: skip
    with pytest.raises(LerfLabelError, match=r"objects\[0\] \(mug\): segmentation must be a polygon"):
        load_lerf_labels(tmp_path)
    labels = {"frame_00041": read_frame_label(FIGURINES_LABEL)}
    with pytest.raises(LerfLabelError, match="frame_00041.jpg', which is no frame of the dataset"):
        match_labelled_frames(labels, ["frame_00040", "frame_00042"])
    assert match_labelled_frames(labels, ["frame_00041"]) == ["frame_00041"]


def test_synthetic_scene_in_lerf_layout(small_scene: Path, tmp_path: Path) -> None:
    """Polygons traced from the GT instance maps fill back to the pixel masks, and the selection IoU measured
    against them reproduces the one against the pixel masks within 0.02."""
    gt = load_ground_truth(small_scene, require_points=False)
    stems = ["frame_00000", "frame_00005", "frame_00011"]
    scene, label_dir = export_lerf_layout(small_scene, tmp_path, "tabletop", stems)
    assert find_label_dir(scene) == label_dir and not (scene / "instances.json").exists()
    labels = load_lerf_labels(label_dir)
    assert list(labels) == stems
    rng = np.random.default_rng(0)
    worst = 0.0
    for stem in stems:
        instance_map = gt.instance_map(stem)
        masks = labels[stem].category_masks()
        for category in gt.categories:
            pixels = np.isin(instance_map, gt.instances_of_category(category))
            if not pixels.any():
                assert category not in masks
                continue
            assert mask_iou(masks[category], pixels) > 0.97
            # A "prediction": the pixel mask shifted by up to 2 pixels with 2% of all pixels flipped.
            predicted = np.roll(pixels, tuple(rng.integers(-2, 3, size=2)), axis=(0, 1)) ^ (
                rng.random(pixels.shape) < 0.02
            )
            worst = max(worst, abs(mask_iou(predicted, masks[category]) - mask_iou(predicted, pixels)))
    print(f"largest |IoU(polygon labels) - IoU(pixel labels)| = {worst:.4f}")
    assert worst < 0.02
    # One connected part gives one polygon, whose fill is the part up to its boundary.
    part = np.zeros((30, 40), bool)
    part[5:20, 8:30] = True
    part[12:16, 14:20] = False  # a hole: not traced
    (polygon,) = trace_mask_polygons(part)
    assert fill_polygon(polygon, 30, 40).sum() == 15 * 22


def test_synthetic_scene_in_scannet_layout(small_scene: Path, tmp_path: Path) -> None:
    scene, expected = export_scannet_layout(small_scene, tmp_path)
    assert sorted(p.name for p in scene.iterdir()) == [
        "color", "depth", "ilov3splat_cache", "intrinsic", "pose", "scene0000_00.aggregation.json",
        "scene0000_00_vh_clean_2.0.010000.segs.json", "scene0000_00_vh_clean_2.ply",
    ]  # fmt: skip
    gt = load_ground_truth(small_scene)
    mesh = gt.points[::MESH_STRIDE]  # the exported mesh's vertices
    annotations = load_scannet_annotations(scene)
    np.testing.assert_allclose(annotations.points, mesh)
    np.testing.assert_array_equal(annotations.instance, expected)
    assert (expected == 0).any() and (expected == -1).any()
    assert annotations.labels == gt.instance_categories
    # Excluding nothing: the floor becomes one more instance (its objectId + 1).
    kept = load_scannet_annotations(scene, exclude_classes=())
    floor = max(gt.instance_ids) + 1
    np.testing.assert_array_equal(kept.instance, np.where(expected == 0, floor, expected))
    assert kept.labels[floor] == "floor"
    # nerfstudio's reader (open3d) sees the same vertices.
    import open3d as o3d

    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(scene / "scene0000_00_vh_clean_2.ply")).points),
                               mesh, atol=1e-6)  # fmt: skip
    assert read_ply_vertices(scene / "scene0000_00_vh_clean_2.ply")["red"].dtype == np.uint8
    # Files of different scenes: one line naming the segments file.
    segs = scene / "scene0000_00_vh_clean_2.0.010000.segs.json"
    data = json.loads(segs.read_text())
    segs.write_text(json.dumps({**data, "segIndices": data["segIndices"][:-1]}))
    with pytest.raises(ScanNetError, match="segs.json: .* segIndices for .* mesh vertices"):
        load_scannet_annotations(scene)


def test_a_run_config_from_before_the_selection_settings_were_nested_still_loads() -> None:
    # nerfstudio reads config.yml with yaml's full loader; runs written earlier kept the flat selection fields.
    import yaml

    from ilov3splat_ns.evaluation.protocols import EvaluationSelection, SemanticEvalConfig

    old = yaml.load("!!python/object:ilov3splat_ns.evaluation.protocols.SemanticEvalConfig\n"
                    "selection_threshold: 0.7\nselection_min_score: 0.1\niou_threshold: 0.3\n",
                    Loader=yaml.Loader)  # fmt: skip
    assert old.selection == EvaluationSelection(threshold=0.7, min_score=0.1) and old.iou_threshold == 0.3
    assert not hasattr(old, "selection_threshold")
    # Today's file round-trips, with the evaluation's floor of 0 (every labelled category gets its best cluster).
    again = yaml.load(yaml.dump(SemanticEvalConfig()), Loader=yaml.Loader)
    assert again.selection == EvaluationSelection() and again.selection.min_score == 0.0
