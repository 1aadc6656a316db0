"""The object map without a run: format round trip, queries on known embeddings, boxes, frames (no training)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from object_maps import CATEGORIES, DIM, write_map

from ilov3splat_ns.encoders.oracle import category_embedding
from ilov3splat_ns.object_map import MapQueryError, ObjectMap, ObjectMapError
from ilov3splat_ns.object_map.format import (
    MANIFEST_NAME,
    default_vocabulary_path,
    read_vocabulary,
)
from ilov3splat_ns.object_map.frames import SceneFrame, sh_rotation
from ilov3splat_ns.object_map.geometry import object_boxes, oriented_box
from ilov3splat_ns.query.relevancy import lerf_relevancy, select_instances


def test_query_on_known_embeddings(tmp_path: Path) -> None:
    # Objects 0..3 carry exactly the oracle's category embeddings (the oracle's unknown words are orthogonal to them, its generic ones not).
    rows = [category_embedding(c, DIM) for c in CATEGORIES]
    scene = write_map(tmp_path / "map", np.stack(rows), semantic=[0, 1, 2, 2])
    mug = scene.query("red mug")
    assert mug.ids == [0]
    # Relevancy of an exact match: sigmoid((1 - max_n n·e) / 0.1) (the oracle's generic negatives).
    canonical = scene.canonical_negatives()
    expected = 1 / (1 + math.exp(-(1.0 - float((canonical @ rows[0]).max())) / 0.1))
    assert mug.matches[0].score == pytest.approx(expected, abs=2e-3)  # float16 storage
    assert mug.matches[0].score > 0.99
    assert scene.query("purple elephant").is_empty  # unrelated: far below min_score 0.55
    many = scene.query(["blue plate", "green chair"])
    assert [r.ids for r in many] == [[1], [2]]
    # A query between chair and armchair matches both; the negative "armchair" drops the armchair.
    encoder = scene.text_encoder()
    between = (encoder.embed("green chair") + encoder.embed("armchair")) / 2
    scene._text_cache["chair-ish"] = between / np.linalg.norm(between)
    assert sorted(scene.query("chair-ish").ids) == [2, 3]
    result = scene.query("chair-ish", negatives=["armchair"])
    assert result.ids == [2]
    assert result.dropped_by_negative[2:].tolist() == [False, True]
    # Semantic level: objects 2 and 3 share a stage-1 cluster, so "green chair" returns both when their
    # Gaussian-weighted mean passes.
    assert sorted(scene.query("chair-ish", score_level="semantic").ids) == [2, 3]
    with pytest.raises(MapQueryError, match="empty query"):
        scene.query(" ")
    with pytest.raises(MapQueryError, match="--threshold"):
        scene.query("red mug", threshold=1.5)


def test_map_selection_equals_select_instances_on_constant_instances(tmp_path: Path) -> None:
    """When every Gaussian of an instance has the instance's embedding, the full query's per-Gaussian mean
    relevancy equals the relevancy of the instance's mean: both selections must agree exactly."""
    gen = np.random.default_rng(0)
    k, dim = 12, DIM
    base = gen.standard_normal((3, dim))
    embeddings = base[gen.integers(0, 3, k)] + 0.6 * gen.standard_normal((k, dim))
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
    embeddings = embeddings.astype(np.float16).astype(np.float32)  # what the map stores
    counts = gen.integers(3, 9, k)
    semantic = gen.integers(0, 5, k)
    scene = write_map(tmp_path / "map", embeddings, semantic=semantic.tolist(), counts=counts.tolist())
    labels = torch.from_numpy(np.repeat(np.arange(k), counts))
    per_gaussian = torch.from_numpy(embeddings)[labels]
    texts = [f"q{i}" for i in range(6)]
    queries = base[[0, 1, 2, 0, 1, 2]] + 0.3 * gen.standard_normal((6, dim))
    for text, row in zip(texts, queries):
        scene._text_cache[text] = (row / np.linalg.norm(row)).astype(np.float32)
    negative = "neg"
    scene._text_cache[negative] = embeddings[0]
    canonical = torch.from_numpy(scene.canonical_negatives())
    positives = torch.from_numpy(scene.encode(texts))
    relevancy = lerf_relevancy(per_gaussian, positives, canonical)
    neg_relevancy = lerf_relevancy(per_gaussian, torch.from_numpy(scene.encode([negative])), canonical)
    checked = 0
    for mode, threshold, min_score in (("relative", 0.85, 0.55), ("relative", 0.95, 0.0), ("absolute", 0.6, 0.5)):
        for level in ("instance", "semantic"):
            for negatives in ((), (negative,)):
                full = select_instances(relevancy, labels, threshold, mode,
                                        negative_relevancy=neg_relevancy if negatives else None,
                                        semantic_labels=torch.from_numpy(semantic)[labels] if level == "semantic"
                                        else None, min_score=min_score)  # fmt: skip
                mapped = scene.query(texts, negatives, threshold, mode, min_score, level)
                for f, m in zip(full, mapped):
                    assert [i.id for i in f.instances] == m.ids, (mode, threshold, level, negatives)
                    checked += len(m.ids)
    assert checked > 20  # the cases select something


@pytest.mark.slow
def test_map_files_and_errors(tmp_path: Path) -> None:
    rows = np.stack([category_embedding(c, DIM) for c in CATEGORIES])
    scene = write_map(tmp_path / "map", rows)
    assert scene.gaussian_labels.tolist() == [0, -1, 1, 1]
    assert scene.object(2).centroid.tolist() == [2.0, 0.0, 0.0]
    manifest = json.loads((tmp_path / "map" / MANIFEST_NAME).read_text())
    assert manifest["format"] == "ilov3splat-object-map" and manifest["text_encoder"]["kind"] == "oracle"
    with np.load(tmp_path / "map" / "objects.npz", allow_pickle=False) as arrays:
        assert arrays["embeddings"].dtype == np.float16 and arrays["embeddings"].shape == (4, DIM)
    with pytest.raises(ObjectMapError, match="no such folder"):
        ObjectMap.load(tmp_path / "absent")
    manifest["version"] = 99
    (tmp_path / "map" / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(ObjectMapError, match="version 99"):
        ObjectMap.load(tmp_path / "map")
    (tmp_path / "map" / MANIFEST_NAME).unlink()
    with pytest.raises(ObjectMapError, match="manifest.json: not found"):
        ObjectMap.load(tmp_path / "map")
    # The CLI: one line, exit 2.
    command = [sys.executable, "-m", "ilov3splat_ns.query_cli", "--map", str(tmp_path / "map"), "mug"]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    assert result.returncode == 2 and result.stderr.startswith("error: ") and "Traceback" not in result.stderr


def test_vocabulary_file(tmp_path: Path) -> None:
    labels = read_vocabulary(default_vocabulary_path())
    assert len(labels) >= 80 and "mug" in labels and len(set(labels)) == len(labels)
    path = tmp_path / "v.txt"
    path.write_text("# mine\nmug\n\nmug\nsink\n")
    assert read_vocabulary(path) == ["mug", "sink"]


def test_oriented_box_recovers_a_rotated_box() -> None:
    gen = np.random.default_rng(2)
    half = np.array([0.5, 0.2, 0.1])
    local = gen.uniform(-1, 1, (4000, 3)) * half
    local[:8] = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * half  # the corners
    angle = 0.7
    rotation = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    points = local @ rotation.T + np.array([1.0, 2.0, 3.0])
    center, axes, extents = oriented_box(points)
    # Sample covariance tilts the principal axes slightly: the PCA box is the box to within 1 %.
    np.testing.assert_allclose(extents, half, rtol=1e-2)
    np.testing.assert_allclose(center, [1.0, 2.0, 3.0], atol=2e-3)
    np.testing.assert_allclose(np.abs(axes @ rotation), np.eye(3), atol=1e-2)  # axes = the box's, up to sign
    assert np.linalg.det(axes) == pytest.approx(1.0)
    labels = np.r_[np.zeros(4000, int), np.full(3, 1), -np.ones(2, int)]
    boxes = object_boxes(np.r_[points, np.eye(3), np.full((2, 3), 9.0)], labels, np.array([0, 1]))
    np.testing.assert_allclose(boxes.aabb_min[1], [0, 0, 0])
    np.testing.assert_allclose(boxes.aabb_max[1], [1, 1, 1])
    np.testing.assert_allclose(boxes.centroid[1], [1 / 3] * 3)
    np.testing.assert_allclose(boxes.obb_half_extents[0], extents)


def test_gaussians_to_world_render_the_same() -> None:
    """Undoing the dataparser transform: positions invert it, covariances become Rᵀ Σ R / s², and the SH colour
    seen along a world direction equals the training colour seen along the matching training direction."""
    from ilov3splat_ns.kernels.reference_rasterizer import quat_scale_to_covar, spherical_harmonics

    gen = torch.Generator().manual_seed(3)
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix()
    translation, scale = np.array([0.1, -0.2, 0.3]), 0.7
    frame = SceneFrame.from_dataparser(np.hstack([rotation, translation[:, None]]), scale)
    n, degree = 20, 3
    world_means = np.random.default_rng(4).standard_normal((n, 3))
    train = {
        "means": torch.from_numpy(scale * (world_means @ rotation.T + translation)).float(),
        "scales": torch.randn(n, 3, generator=gen) * 0.3 - 2,
        "quats": torch.randn(n, 4, generator=gen),
        "opacities": torch.randn(n, generator=gen),
        "features_dc": torch.randn(n, 3, generator=gen),
        "features_rest": torch.randn(n, (degree + 1) ** 2 - 1, 3, generator=gen),
    }
    world = frame.gaussians_to_world(train)
    np.testing.assert_allclose(world["means"].numpy(), world_means, atol=1e-5)
    np.testing.assert_allclose(frame.points_to_world(train["means"].double().numpy()), world_means, atol=1e-5)
    r = torch.from_numpy(rotation).float()

    def covariance(p):
        return quat_scale_to_covar(torch.nn.functional.normalize(p["quats"], dim=-1), torch.exp(p["scales"]))

    expected = r.T @ covariance(train) @ r / scale**2
    torch.testing.assert_close(covariance(world), expected, atol=1e-5, rtol=1e-4)
    dirs_world = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1)
    dirs_train = dirs_world @ torch.from_numpy(rotation).T  # d_train = R d_world

    def colour(p, dirs):
        coeffs = torch.cat([p["features_dc"][:, None], p["features_rest"]], dim=1).double()
        return spherical_harmonics(degree, dirs, coeffs)

    torch.testing.assert_close(colour(world, dirs_world), colour(train, dirs_train), atol=1e-6, rtol=1e-6)
    assert not torch.allclose(colour(train, dirs_world), colour(train, dirs_train))  # the rotation matters
    block = sh_rotation(rotation, 1)
    assert abs(block[0, 0] - 1) < 1e-9 and np.abs(block[0, 1:]).max() < 1e-9  # DC untouched


@pytest.mark.slow
def test_map_query_imports_no_model_code(tmp_path: Path) -> None:
    write_map(tmp_path / "map", np.stack([category_embedding(c, DIM) for c in CATEGORIES]))
    script = (
        "import sys\n"
        "from ilov3splat_ns.object_map import ObjectMap\n"
        f"print(ObjectMap.load({str(tmp_path / 'map')!r}).query('blue plate').ids)\n"
        "print(sorted(m for m in sys.modules if m.startswith(('nerfstudio', 'gsplat', 'ilov3splat_ns.'))))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    ids, modules = result.stdout.split("\n")[:2]
    assert ids == "[1]"
    # The map, the encoder protocol, relevancy's scoring and the selection settings: no model, run, query pipeline
    # or nerfstudio.
    allowed = ("ilov3splat_ns.object_map", "ilov3splat_ns.encoders", "ilov3splat_ns.query.relevancy",
               "ilov3splat_ns.query.selection", "ilov3splat_ns.utils", "ilov3splat_ns.errors")  # fmt: skip
    loaded = eval(modules)
    assert "ilov3splat_ns.query.relevancy" in loaded
    assert all(m.startswith(allowed) or m == "ilov3splat_ns.query" for m in loaded), loaded


def test_export_vocabulary_choice(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from ilov3splat_ns.formats.ground_truth import write_instances_json
    from ilov3splat_ns.object_map.export import _vocabulary

    run = SimpleNamespace(scene_dir=tmp_path)
    labels, source = _vocabulary(run, None)  # no instances.json: the packaged household list
    assert labels == read_vocabulary(default_vocabulary_path()) and "household" in source
    write_instances_json(tmp_path / "instances.json", {1: "red mug", 2: "sink"})
    assert _vocabulary(run, None) == (["red mug", "sink"], str(tmp_path / "instances.json"))
    mine = tmp_path / "mine.txt"
    mine.write_text("kettle\n")
    assert _vocabulary(run, mine) == (["kettle"], str(mine))
