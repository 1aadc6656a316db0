"""Text queries over decoded instances (docs/method.md §6) and the export of their results."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ilov3splat_ns.query.export import (
    ExportInputError,
    instance_colors,
    ply_property_names,
    read_gaussians_ply,
    write_gaussians_ply,
    write_mask_png,
)
from ilov3splat_ns.query.relevancy import (
    CANONICAL_NEGATIVES,
    RelevancyInputError,
    SelectionConfig,
    best_scale_relevancy,
    cluster_mean_relevancy,
    default_scales,
    lerf_relevancy,
    representative_indices,
    select_instances,
)


def unit(*values: float) -> torch.Tensor:
    return F.normalize(torch.tensor(values, dtype=torch.float64), dim=0)


def lerf_reference(phi, q, negatives, tau=0.1):
    """LERF's formula written out with math.exp: min_j exp(q·φ/τ) / (exp(q·φ/τ) + exp(n_j·φ/τ))."""
    a = float(q @ phi) / tau
    return min(math.exp(a) / (math.exp(a) + math.exp(float(n @ phi) / tau)) for n in negatives)


# ----------------------------------------------------------------------------------------------------------------
# Relevancy


def test_lerf_relevancy_closed_form_two_negatives():
    q = unit(1, 1, 0)
    negatives = torch.stack([unit(0, 1, 0), unit(1, 0, 1)])
    phi = torch.stack([unit(1, 0, 0), unit(1, 1, 0), unit(0, 0, 1)])
    rel = lerf_relevancy(phi, q, negatives)
    # φ = e1: q·φ = n2·φ = 1/√2, n1·φ = 0 → the worst negative n2 ties with the query: exactly 1/2.
    assert rel[0].item() == pytest.approx(0.5, abs=1e-12)
    # φ = q: q·φ = 1, n1·φ = 1/√2, n2·φ = 1/2 → the worst is n1: 1 / (1 + exp(−10 (1 − 1/√2))).
    assert rel[1].item() == pytest.approx(1.0 / (1.0 + math.exp(-10.0 * (1.0 - 1.0 / math.sqrt(2.0)))), abs=1e-12)
    assert rel[1].item() == pytest.approx(0.949258, abs=1e-6)
    # φ = e3: q·φ = 0, n2·φ = 1/√2 → 1 / (1 + exp(10/√2)) ≈ 8.486e-4.
    assert rel[2].item() == pytest.approx(1.0 / (1.0 + math.exp(10.0 / math.sqrt(2.0))), abs=1e-12)
    for i in range(3):
        assert rel[i].item() == pytest.approx(lerf_reference(phi[i], q, negatives), abs=1e-12)


def test_lerf_relevancy_random_against_formula_and_batch():
    gen = torch.Generator().manual_seed(0)
    phi = F.normalize(torch.randn(50, 16, generator=gen, dtype=torch.float64), dim=-1)
    queries = F.normalize(torch.randn(3, 16, generator=gen, dtype=torch.float64), dim=-1)
    negatives = F.normalize(torch.randn(len(CANONICAL_NEGATIVES), 16, generator=gen, dtype=torch.float64), dim=-1)
    batch = lerf_relevancy(phi, queries, negatives, temperature=0.05)
    assert batch.shape == (3, 50)
    for qi in range(3):
        single = lerf_relevancy(phi, queries[qi], negatives, temperature=0.05)
        torch.testing.assert_close(single, batch[qi])
        expected = [lerf_reference(phi[i], queries[qi], negatives, tau=0.05) for i in range(50)]
        np.testing.assert_allclose(single.numpy(), expected, rtol=1e-10, atol=1e-12)
    # Unnormalised embeddings give the same relevancy (re-normalised inside).
    torch.testing.assert_close(lerf_relevancy(3.0 * phi, queries, negatives, temperature=0.05), batch)


def test_relevancy_orders_by_similarity_to_the_query():
    q = unit(1, 0, 0, 0)
    negatives = torch.stack([unit(0, 0, 0, 1)])
    # Embeddings rotating away from q within the (e1, e2) plane: relevancy must fall monotonically.
    angles = torch.linspace(0, math.pi / 2, 8, dtype=torch.float64)
    phi = torch.stack([torch.cos(angles), torch.sin(angles), torch.zeros(8), torch.zeros(8)], dim=1)
    rel = lerf_relevancy(phi, q, negatives)
    assert bool((rel[1:] < rel[:-1]).all())
    assert rel[-1].item() == pytest.approx(0.5)  # orthogonal to both: a tie


def test_bad_shapes_raise():
    with pytest.raises(RelevancyInputError, match="same CLIP model"):
        lerf_relevancy(torch.zeros(4, 8), torch.zeros(7), torch.zeros(2, 8))
    with pytest.raises(RelevancyInputError, match="CANONICAL_NEGATIVES"):
        lerf_relevancy(torch.zeros(4, 8), torch.zeros(8), torch.zeros(0, 8))
    with pytest.raises(RelevancyInputError, match="labels"):
        select_instances(torch.zeros(5), torch.zeros(4, dtype=torch.long))


# ----------------------------------------------------------------------------------------------------------------
# Selection


def synthetic_scene(num_clusters=5, per_cluster=60, dim=32, seed=0):
    """Per-Gaussian embeddings near one random unit embedding per cluster; labels; positions in separate boxes."""
    gen = torch.Generator().manual_seed(seed)
    centres = F.normalize(torch.randn(num_clusters, dim, generator=gen), dim=-1)
    labels = torch.arange(num_clusters).repeat_interleave(per_cluster)
    emb = F.normalize(centres[labels] + 0.05 * torch.randn(labels.shape[0], dim, generator=gen), dim=-1)
    positions = labels[:, None].float() * 10.0 + torch.rand(labels.shape[0], 3, generator=gen)
    negatives = F.normalize(torch.randn(4, dim, generator=gen), dim=-1)
    return centres, labels, emb, positions, negatives


def test_query_picks_the_right_cluster():
    centres, labels, emb, positions, negatives = synthetic_scene()
    gen = torch.Generator().manual_seed(1)
    query = F.normalize(centres[3] + 0.3 * F.normalize(torch.randn(centres.shape[1], generator=gen), dim=0), dim=0)
    selection = select_instances(lerf_relevancy(emb, query, negatives), labels, positions=positions)
    assert [inst.id for inst in selection.instances] == [3]
    assert torch.equal(selection.mask, labels == 3)
    inst = selection.instances[0]
    assert torch.equal(inst.gaussian_indices, torch.nonzero(labels == 3).reshape(-1))
    torch.testing.assert_close(inst.centroid, positions[labels == 3].mean(0))
    torch.testing.assert_close(inst.bbox[0], positions[labels == 3].amin(0))
    torch.testing.assert_close(inst.bbox[1], positions[labels == 3].amax(0))
    assert inst.score == pytest.approx(selection.cluster_scores[3].item())
    # Batched queries give one selection each.
    batch = select_instances(lerf_relevancy(emb, centres[[1, 4]], negatives), labels)
    assert [[i.id for i in s.instances] for s in batch] == [[1], [4]]


def relevancy_with_cluster_means(means, per_cluster=4):
    """[K * per_cluster] relevancy whose cluster k has mean means[k] (values means[k] ± 0.01)."""
    jitter = torch.tensor([-0.01, 0.01] * (per_cluster // 2))
    rel = torch.cat([m + jitter for m in torch.tensor(means)])
    labels = torch.arange(len(means)).repeat_interleave(per_cluster)
    return rel, labels


def test_relative_vs_absolute_threshold():
    rel, labels = relevancy_with_cluster_means([0.9, 0.8, 0.6, 0.7])
    ids, means = cluster_mean_relevancy(rel, labels)
    torch.testing.assert_close(means, torch.tensor([0.9, 0.8, 0.6, 0.7]))
    relative = select_instances(rel, labels, threshold=0.85, mode="relative")  # bar 0.765
    assert [i.id for i in relative.instances] == [0, 1]
    absolute = select_instances(rel, labels, threshold=0.75, mode="absolute")
    assert [i.id for i in absolute.instances] == [0, 1]
    absolute_high = select_instances(rel, labels, threshold=0.85, mode="absolute")
    assert [i.id for i in absolute_high.instances] == [0]
    relative_loose = select_instances(rel, labels, threshold=0.7, mode="relative")  # bar 0.63
    assert [i.id for i in relative_loose.instances] == [0, 1, 3]  # highest score first


def test_weighted_cluster_means():
    # Points 0, 1 in cluster 0 with weights 1 and 3; point 2 alone in cluster 5; point 3 is noise.
    rel = torch.tensor([[0.2, 0.6, 0.9, 1.0]])
    ids, means = cluster_mean_relevancy(rel, torch.tensor([0, 0, 5, -1]), torch.tensor([1.0, 3.0, 2.0, 7.0]))
    assert ids.tolist() == [0, 5]
    torch.testing.assert_close(means, torch.tensor([[(0.2 + 3 * 0.6) / 4, 0.9]]))
    with pytest.raises(RelevancyInputError, match="weights"):
        cluster_mean_relevancy(rel, torch.tensor([0, 0, 5, -1]), torch.ones(3))


def test_selection_config_defaults_and_checks():
    # The one set of defaults: ilov3splat-query's (relative 0.85 of the best, floor 0.55, instance level).
    default = SelectionConfig()
    assert (default.threshold, default.threshold_mode, default.min_score, default.score_level) == (
        0.85, "relative", 0.55, "instance")  # fmt: skip
    assert default.manifest() == {"threshold": 0.85, "threshold_mode": "relative", "min_score": 0.55}
    for bad, flag in ((SelectionConfig(threshold=float("nan")), "--threshold nan"),
                      (SelectionConfig(min_score=1.5), "--min-score 1.5"),
                      (SelectionConfig(threshold_mode="best"), "--threshold-mode best"),
                      (SelectionConfig(score_level="pixel"), "--score-level pixel")):  # fmt: skip
        with pytest.raises(ValueError, match=flag):
            bad.check(ValueError)
    assert default.check() is default


def test_negative_prompt_removes_a_cluster():
    rel, labels = relevancy_with_cluster_means([0.9, 0.8, 0.5])
    neg, _ = relevancy_with_cluster_means([0.95, 0.6, 0.4])  # matches cluster 0 better than the query does
    selection = select_instances(rel, labels, negative_relevancy=neg)
    # Cluster 0 dropped; the relative bar is then taken against the best remaining cluster (0.8 → 0.68).
    assert selection.dropped_by_negative.tolist() == [True, False, False]
    assert [i.id for i in selection.instances] == [1]
    # Several prompts [P, N]: any one of them can drop a cluster.
    neg2, _ = relevancy_with_cluster_means([0.1, 0.85, 0.1])
    both = select_instances(rel, labels, negative_relevancy=torch.stack([neg, neg2]))
    assert [i.id for i in both.instances] == [2]
    # Per query [Q, P, N].
    rel_q = torch.stack([rel, rel])
    per_query = select_instances(rel_q, labels, negative_relevancy=torch.stack([neg[None], neg2[None]]))
    assert [[i.id for i in s.instances] for s in per_query] == [[1], [0]]


def test_no_match_gives_an_empty_selection():
    rel, labels = relevancy_with_cluster_means([0.55, 0.52])
    for selection in (
        select_instances(rel, labels, threshold=0.9, mode="absolute"),
        select_instances(rel, labels, min_score=0.6),
        select_instances(rel, torch.full_like(labels, -1)),  # everything is noise
    ):
        assert selection.is_empty
        assert selection.instances == [] and not bool(selection.mask.any())
        assert selection.gaussian_indices.numel() == 0
    # Every cluster dropped by a negative prompt.
    assert select_instances(rel, labels, negative_relevancy=rel + 0.1).is_empty


def test_semantic_level_selection_returns_every_instance_of_a_kept_cluster():
    # Stage-1 cluster 0 = instances 0 and 1 (two chairs), cluster 1 = instance 2.
    rel, labels = relevancy_with_cluster_means([0.9, 0.7, 0.75])
    semantic = torch.tensor([0, 0, 1]).repeat_interleave(4)
    by_instance = select_instances(rel, labels)  # bar 0.765: instance 1 (0.7) is lost
    assert [i.id for i in by_instance.instances] == [0]
    by_semantic = select_instances(rel, labels, semantic_labels=semantic)  # cluster means 0.8, 0.75 → both ≥ 0.68
    assert sorted(i.id for i in by_semantic.instances) == [0, 1, 2]
    strict = select_instances(rel, labels, semantic_labels=semantic, threshold=0.95)  # bar 0.76
    assert sorted(i.id for i in strict.instances) == [0, 1]
    assert [round(i.score, 6) for i in strict.instances] == [0.9, 0.7]


def test_best_scale_sweep_finds_the_scale_where_the_object_matches():
    centres, labels, emb, _, negatives = synthetic_scene()
    target = centres[2]
    distractor = F.normalize(centres[0] + centres[1], dim=0)

    scales = default_scales()
    peak = scales[11].item()

    def embed_fn(scale: float) -> torch.Tensor:
        # Cluster 2 looks like the query only near one scale (like a part / whole granularity).
        weight = math.exp(-(((scale - peak) / 0.01) ** 2))
        out = emb.clone()
        out[labels == 2] = F.normalize(weight * target + (1.0 - weight) * distractor, dim=0)
        return out

    negative_prompt = F.normalize(centres[4], dim=0)[None]
    sweep = best_scale_relevancy(embed_fn, None, target, negatives, labels, negative_prompts=negative_prompt)
    assert scales.shape == (20,) and scales[0].item() == pytest.approx(0.05) and scales[-1].item() == pytest.approx(0.5)
    expected = peak
    assert sweep.best_scale.item() == pytest.approx(expected)
    assert sweep.scale_scores.shape == (20,)
    assert int(sweep.scale_scores.argmax()) == 11
    torch.testing.assert_close(sweep.relevancy, lerf_relevancy(embed_fn(expected), target, negatives))
    torch.testing.assert_close(sweep.negative_relevancy, lerf_relevancy(embed_fn(expected), negative_prompt, negatives))
    # Batched: each query gets its own best scale; cluster 3's embedding never changes → its best is the first.
    batch = best_scale_relevancy(embed_fn, None, torch.stack([target, centres[3]]), negatives, labels)
    assert batch.best_scale.tolist() == pytest.approx([expected, scales[0].item()])
    assert batch.relevancy.shape == (2, labels.shape[0])


def test_representative_indices():
    labels = torch.tensor([0] * 500 + [1] * 10 + [-1] * 30 + [2] * 300)
    idx = representative_indices(labels, max_per_cluster=100, seed=3)
    picked = labels[idx]
    assert torch.bincount(picked).tolist() == [100, 10, 100]
    assert bool((idx[1:] > idx[:-1]).all())
    assert torch.equal(idx, representative_indices(labels, max_per_cluster=100, seed=3))
    assert not torch.equal(idx, representative_indices(labels, max_per_cluster=100, seed=4))


# ----------------------------------------------------------------------------------------------------------------
# Export


def random_gaussians(n=37, sh_degree=3, seed=0):
    rng = np.random.default_rng(seed)
    k = (sh_degree + 1) ** 2 - 1
    return dict(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        scales=rng.normal(-4, 1, size=(n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        opacities=rng.normal(size=(n,)).astype(np.float32),
        sh_dc=rng.normal(size=(n, 3)).astype(np.float32),
        sh_rest=rng.normal(size=(n, k, 3)).astype(np.float32) if k else None,
    )


def test_ply_round_trip(tmp_path):
    g = random_gaussians()
    path = tmp_path / "splat.ply"
    assert write_gaussians_ply(path, **{k: torch.from_numpy(v) for k, v in g.items()}) == 37
    back = read_gaussians_ply(path)
    for key in ("means", "scales", "quats", "opacities", "sh_dc", "sh_rest"):
        np.testing.assert_array_equal(back[key], g[key])
    assert os.listdir(tmp_path) == ["splat.ply"]  # no temporary left behind
    # Degree 0: no f_rest properties.
    g0 = random_gaussians(sh_degree=0)
    write_gaussians_ply(tmp_path / "dc.ply", **g0)
    back0 = read_gaussians_ply(tmp_path / "dc.ply")
    assert back0["sh_rest"].shape == (37, 0, 3)
    assert list(back0["properties"]) == ply_property_names(0)


def test_ply_layout_is_the_standard_3dgs_one(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    g = random_gaussians(sh_degree=1)
    path = tmp_path / "splat.ply"
    write_gaussians_ply(path, **g)
    ply = plyfile.PlyData.read(str(path))
    assert ply.text is False and ply.byte_order == "<"
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    assert names == (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(9)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )
    assert all(p.val_dtype in ("f4", "float32") for p in vertex.properties)
    # Channel-major f_rest: f_rest_{c * K + j} = coefficient j of channel c (K = 3 at degree 1).
    for c in range(3):
        for j in range(3):
            np.testing.assert_array_equal(vertex[f"f_rest_{c * 3 + j}"], g["sh_rest"][:, j, c])
    np.testing.assert_array_equal(vertex["rot_0"], g["quats"][:, 0])  # w first
    np.testing.assert_array_equal(vertex["nx"], 0.0)


def test_ply_matches_nerfstudio_exporter(tmp_path):
    """Same properties, order and values as nerfstudio's own ns-export gaussian-splat writer."""
    from collections import OrderedDict

    exporter = pytest.importorskip("nerfstudio.scripts.exporter")
    g = random_gaussians(n=12, sh_degree=2)
    n = 12
    # What ExportGaussianSplat.main builds from a splatfacto model (shs_rest is [N, K, 3] there).
    tensors = OrderedDict()
    for i, axis in enumerate("xyz"):
        tensors[axis] = g["means"][:, i]
    for axis in ("nx", "ny", "nz"):
        tensors[axis] = np.zeros(n, dtype=np.float32)
    for i in range(3):
        tensors[f"f_dc_{i}"] = g["sh_dc"][:, i, None]
    rest = torch.from_numpy(g["sh_rest"]).transpose(1, 2).contiguous().numpy().reshape((n, -1))
    for i in range(rest.shape[-1]):
        tensors[f"f_rest_{i}"] = rest[:, i, None]
    tensors["opacity"] = g["opacities"][:, None]
    for i in range(3):
        tensors[f"scale_{i}"] = g["scales"][:, i, None]
    for i in range(4):
        tensors[f"rot_{i}"] = g["quats"][:, i, None]
    exporter.ExportGaussianSplat.write_ply(str(tmp_path / "ns.ply"), n, tensors)
    write_gaussians_ply(tmp_path / "ours.ply", **g)
    ns, ours = read_gaussians_ply(tmp_path / "ns.ply"), read_gaussians_ply(tmp_path / "ours.ply")
    assert list(ns["properties"]) == list(ours["properties"])
    for key in ("means", "scales", "quats", "opacities", "sh_dc", "sh_rest"):
        np.testing.assert_array_equal(ns[key], ours[key])
    # The bodies are byte-identical (headers differ only in comments).
    assert (tmp_path / "ns.ply").read_bytes().split(b"end_header\n", 1)[1] == (
        (tmp_path / "ours.ply").read_bytes().split(b"end_header\n", 1)[1]
    )


def test_ply_bad_input(tmp_path):
    g = random_gaussians()
    g["means"][5, 1] = np.nan
    with pytest.raises(ExportInputError, match="1 Gaussians have NaN"):
        write_gaussians_ply(tmp_path / "bad.ply", **g)
    assert not any(tmp_path.iterdir())
    g = random_gaussians()
    g["quats"] = g["quats"][:, :3]
    with pytest.raises(ExportInputError, match=r"quats.*\(37, 4\)"):
        write_gaussians_ply(tmp_path / "bad.ply", **g)
    with pytest.raises(FileNotFoundError):
        read_gaussians_ply(tmp_path / "missing.ply")


def test_mask_png_round_trip(tmp_path):
    from PIL import Image

    mask = np.zeros((7, 11), dtype=bool)
    mask[2:5, 3:9] = True
    write_mask_png(tmp_path / "m.png", torch.from_numpy(mask))
    image = np.asarray(Image.open(tmp_path / "m.png"))
    assert image.dtype == np.uint8 and image.shape == (7, 11)
    np.testing.assert_array_equal(image, mask.astype(np.uint8) * 255)


def test_instance_colors_distinct_and_deterministic():
    labels = torch.tensor([-1, 0, 1, 2, 0, -1] + list(range(3, 64)))
    colors = instance_colors(labels)
    assert colors.shape == (labels.shape[0], 3) and colors.dtype == torch.float32
    assert bool((colors >= 0).all() and (colors <= 1).all())
    torch.testing.assert_close(colors[0], torch.tensor([0.5, 0.5, 0.5]))
    torch.testing.assert_close(colors[1], colors[4])  # same id, same colour
    torch.testing.assert_close(colors, instance_colors(labels))
    np.testing.assert_array_equal(instance_colors(labels.numpy()), colors.numpy())
    per_id = instance_colors(torch.arange(64))
    gaps = torch.cdist(per_id, per_id) + torch.eye(64) * 10
    assert gaps.min().item() > 0.03  # 64 ids, no two alike
    neighbours = (per_id[1:] - per_id[:-1]).norm(dim=1)
    assert neighbours.min().item() > 0.3  # consecutive ids clearly different
