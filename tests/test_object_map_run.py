"""The object map of the session's demo-size run (conftest's `semantic_run`: the demo's scene, seed 0, at 112x84):
exported with `ilov3splat-export-map`, then queried alone. Its answers must be the full query's instances on the same
run. The values reached are printed (pytest -s).
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys

import numpy as np
import pytest
import runs

from ilov3splat_ns.formats.ground_truth import load_ground_truth
from ilov3splat_ns.object_map import ObjectMap
from ilov3splat_ns.object_map.export import ExportMapConfig, run_export
from ilov3splat_ns.query.export import read_gaussians_ply
from ilov3splat_ns.query.scene_query import answer_queries
from ilov3splat_ns.query.selection import SelectionConfig
from ilov3splat_ns.trained_run import TrainedRun

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def exported(semantic_run, tmp_path_factory):
    """(run, map folder): the semantic run's object map, exported by the console script's code."""
    folder = tmp_path_factory.mktemp("object_map") / "map"
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        code = runs.console(run_export, ExportMapConfig, "--load-config", semantic_run, "--output-dir", folder)
    assert code == 0
    assert "objects" in stdout.getvalue() and (folder / "manifest.json").is_file()
    return TrainedRun.load(semantic_run), folder


def test_map_answers_equal_the_full_query(exported) -> None:
    run, folder = exported
    scene = ObjectMap.load(folder)
    categories = list(load_ground_truth(run.scene_dir, require_points=False).categories)
    texts = categories + ["purple elephant"]
    full = answer_queries(run, texts)
    mapped = scene.query(texts)
    for text, f, m in zip(texts, full, mapped):
        print(f"{text!r}: full {[(i.id, round(i.score, 3)) for i in f.selection.instances]} (scale {f.scale:.3f}), "
              f"map {[(x.object.id, round(x.score, 3)) for x in m.matches]}")  # fmt: skip
        assert sorted(i.id for i in f.selection.instances) == sorted(m.ids), text
    assert all(not m.is_empty for m in mapped[:-1]) and mapped[-1].is_empty
    assert len(mapped[categories.index("red ball")].ids) == 2  # the demo's two red balls stay two objects
    # Negatives and an absolute threshold, as in the normal query. (The map scores an object by its mean embedding,
    # the full query by its Gaussians' mean relevancy at the query's scale: objects that do not match score within
    # ~0.07 of each other, so a bar placed in that band, e.g. absolute 0.7, can split them differently. On the
    # semantic run the map's matching objects score 0.89-0.995, the full query's 0.98-0.99: absolute 0.85 lies
    # below both; 0.9, set on the former 250-step 80x60 run, cut the map's yellow cone at 0.888.)
    for negatives, mode, threshold in ((("blue box",), "relative", 0.85), ((), "absolute", 0.85)):
        full = answer_queries(run, texts, negatives=negatives,
                              selection=SelectionConfig(threshold=threshold, threshold_mode=mode))  # fmt: skip
        mapped = scene.query(texts, negatives, threshold, mode)
        assert [sorted(i.id for i in f.selection.instances) for f in full] == [sorted(m.ids) for m in mapped]
        assert sum(len(m.ids) for m in mapped) >= len(categories)


def test_map_geometry_labels_and_files(exported) -> None:
    run, folder = exported
    scene = ObjectMap.load(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["text_encoder"] == run.semantics.text_encoder.to_json()
    assert manifest["source"]["checkpoint"] == run.checkpoint.name
    clustering = run.clustering()
    assert len(scene) == clustering.num_instances
    np.testing.assert_array_equal(scene.gaussian_labels, clustering.labels.numpy())
    # Everything in the world frame of transforms.json: scene.ply is the run's Gaussians mapped back, and every
    # ground-truth object has a map object whose centroid lies within 3 cm, labelled with its category.
    ply = read_gaussians_ply(folder / "scene.ply")
    np.testing.assert_allclose(ply["means"], run.gaussians_in_scene_frame(), atol=1e-5)
    gt = load_ground_truth(run.scene_dir, require_points=True, check_maps=False)
    centroids = np.stack([o.centroid for o in scene.objects])
    for instance_id in gt.instance_ids:
        points = gt.points[gt.point_instance == instance_id]
        distance = np.linalg.norm(centroids - points.mean(axis=0), axis=1)
        nearest = scene.objects[int(np.argmin(distance))]
        half = (points.max(axis=0) - points.min(axis=0)) / 2
        print(f"GT {instance_id} {gt.instance_categories[instance_id]}: object {nearest.id} at {distance.min():.4f}, "
              f"labels {nearest.labels[:2]}, AABB half {np.round((nearest.aabb_max - nearest.aabb_min) / 2, 3)} "
              f"vs GT {np.round(half, 3)}, visible mass {nearest.visible_opacity_mass:.4f}")  # fmt: skip
        assert distance.min() < 0.03
        # label scores on the semantic run: 0.888 (yellow cone) to 0.995; > 0.9 was set on the former 250-step run
        assert nearest.labels[0][0] == gt.instance_categories[instance_id] and nearest.labels[0][1] > 0.85
        assert len(nearest.labels) == min(5, len(gt.categories))
        np.testing.assert_allclose((nearest.aabb_max - nearest.aabb_min) / 2, half, atol=0.04)
        assert np.all(nearest.obb_half_extents <= np.linalg.norm(half) + 0.04)
        one = read_gaussians_ply(folder / nearest.ply)
        assert len(one["means"]) == nearest.num_gaussians == int((scene.gaussian_labels == nearest.id).sum())
        assert nearest.visible_opacity_mass > 0
    # The table (the largest object) covers most of each view.
    largest = max(scene.objects, key=lambda o: o.num_gaussians)
    assert largest.visible_opacity_mass == max(o.visible_opacity_mass for o in scene.objects)


def test_map_query_cli_needs_no_model(exported) -> None:
    _, folder = exported
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from ilov3splat_ns.query_cli import QueryConfig, run_query\n"
        f"summary = run_query(QueryConfig(queries=('red ball', 'purple elephant'), map=Path({str(folder)!r})))\n"
        "assert not [m for m in sys.modules if m.startswith('nerfstudio')], 'nerfstudio imported'\n"
        "print('instances', len(summary['queries'][0]['instances']), len(summary['queries'][1]['instances']))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "instances 2 0" in result.stdout and "'purple elephant': no match" in result.stdout
    summary = json.loads((folder / "queries" / "summary.json").read_text())
    assert [q["matched"] for q in summary["queries"]] == [True, False]
    assert summary["queries"][0]["instances"][0]["obb"]["half_extents"]
