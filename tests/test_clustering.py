"""Instance decoding (docs/method.md §6): stage-1 HDBSCAN, stage-2 DBSCAN, the large-scene reduction."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.metrics import adjusted_rand_score

from ilov3splat_ns.clustering.two_stage import (
    ClusteringConfig,
    ClusteringInputError,
    cluster_instances,
    fragment_parents,
    nearest_neighbors,
    relabel_by_first_index,
)

# Blob k: features of feature-blob FEATURE_OF[k], position around CENTRE[k]. Objects 4 and 5 share features but
# lie 12 units apart: only stage 2 can tell them apart.
FEATURE_OF = [0, 1, 2, 3, 4, 4]
CENTRES = np.array([[0, 0, 0], [6, 0, 0], [0, 6, 0], [6, 6, 0], [0, 0, 6], [12, 12, 12]], dtype=np.float64)


def make_blobs(per_object: int = 300, num_noise: int = 60, seed: int = 0):
    """features [N, 8], positions [N, 3], gt object [N] (-1 for the uniform noise Gaussians)."""
    rng = np.random.default_rng(seed)
    feature_centres = rng.normal(scale=3.0, size=(5, 8))
    feats, pos, gt = [], [], []
    for k, (f, c) in enumerate(zip(FEATURE_OF, CENTRES)):
        feats.append(feature_centres[f] + 0.1 * rng.normal(size=(per_object, 8)))
        pos.append(c + 0.5 * rng.normal(size=(per_object, 3)))
        gt += [k] * per_object
    feats.append(rng.uniform(-12, 12, size=(num_noise, 8)))
    pos.append(rng.uniform(-2, 14, size=(num_noise, 3)))
    gt += [-1] * num_noise
    # Shuffle so that nothing depends on objects being contiguous.
    perm = rng.permutation(len(gt))
    return np.concatenate(feats)[perm], np.concatenate(pos)[perm], np.array(gt)[perm]


@pytest.fixture(scope="module")
def blobs():
    return make_blobs()


def test_stage2_splits_objects_that_share_features(blobs):
    feats, pos, gt = blobs
    result = cluster_instances(torch.from_numpy(feats).float(), torch.from_numpy(pos).float())
    labels = result.labels.numpy()
    objects = gt >= 0
    assert result.num_semantic == 5  # stage 1 cannot separate objects 4 and 5
    assert result.num_instances == 6
    assert adjusted_rand_score(gt[objects], labels[objects]) > 0.98
    # Objects 4 and 5: one stage-1 cluster, two instances.
    sem = result.semantic_labels.numpy()
    assert len(set(sem[gt == 4]) | set(sem[gt == 5]) - {-1}) == 1
    assert set(labels[gt == 4]) - {-1} != set(labels[gt == 5]) - {-1}
    # Uniform noise in feature space is dropped, and stage 2 drops few object Gaussians.
    assert (labels[~objects] == -1).mean() > 0.95
    assert (labels[objects] == -1).mean() < 0.03
    assert result.labels.dtype == torch.int64 and result.labels.shape == (gt.shape[0],)


def test_without_stage2_instances_are_the_stage1_clusters(blobs):
    feats, pos, gt = blobs
    result = cluster_instances(feats, pos, config=ClusteringConfig(spatial_refine=False))
    assert result.num_instances == 5
    assert torch.equal(result.labels, result.semantic_labels)
    assert result.spatial_eps is None


def test_stage2_never_merges_different_stage1_clusters():
    # Two feature clusters filling the same ball in space: stage 2 must keep them apart (the lifted 4th axis).
    rng = np.random.default_rng(1)
    n = 400
    feats = np.concatenate([rng.normal(0, 0.1, (n, 8)), rng.normal(5, 0.1, (n, 8))])
    pos = rng.normal(0, 1.0, (2 * n, 3))
    gt = np.repeat([0, 1], n)
    labels = cluster_instances(feats, pos).labels.numpy()
    kept = labels >= 0
    assert kept.mean() > 0.95
    assert adjusted_rand_score(gt[kept], labels[kept]) == pytest.approx(1.0)


def test_summaries_match_numpy(blobs):
    feats, pos, _ = blobs
    result = cluster_instances(feats, pos)
    labels = result.labels.numpy()
    for k in range(result.num_instances):
        members = pos[labels == k]
        assert int(result.counts[k]) == members.shape[0]
        np.testing.assert_allclose(result.centroids[k].numpy(), members.mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(result.bbox_min[k].numpy(), members.min(0), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(result.bbox_max[k].numpy(), members.max(0), rtol=1e-6, atol=1e-6)
        assert set(result.semantic_labels.numpy()[labels == k]) == {int(result.instance_semantic[k])}
    # Canonical numbering: instance ids appear in order of their first Gaussian.
    first = [np.flatnonzero(labels == k)[0] for k in range(result.num_instances)]
    assert first == sorted(first)


def test_deterministic(blobs):
    feats, pos, _ = blobs
    a = cluster_instances(feats, pos).labels
    b = cluster_instances(feats.copy(), pos.copy()).labels
    assert torch.equal(a, b)


def test_fixed_spatial_eps(blobs):
    feats, pos, gt = blobs
    # A radius wider than the scene joins everything of one stage-1 cluster: objects 4 and 5 merge again.
    merged = cluster_instances(feats, pos, config=ClusteringConfig(spatial_eps=100.0))
    assert merged.num_instances == 5
    assert torch.allclose(merged.spatial_eps, torch.full((5,), 100.0, dtype=torch.float64))


def test_sklearn_and_hdbscan_backends_agree(blobs):
    pytest.importorskip("hdbscan")
    feats, pos, _ = blobs
    for refine in (False, True):
        a = cluster_instances(feats, pos, config=ClusteringConfig(backend="sklearn", spatial_refine=refine))
        b = cluster_instances(feats, pos, config=ClusteringConfig(backend="hdbscan", spatial_refine=refine))
        assert (a.backend, b.backend) == ("sklearn", "hdbscan")
        # Same min_samples convention on both (scikit-learn gets +1): the very same partition, noise included.
        assert torch.equal(a.labels, b.labels)


def test_backends_agree_where_min_samples_convention_matters():
    pytest.importorskip("hdbscan")
    # Overlapping blobs in heavy noise: here scikit-learn's min_samples = k (instead of k + 1) would mark 6 (k=5)
    # and 2 (k=10) fewer Gaussians as noise than the hdbscan package, and its approx MST would change ~2 %.
    rng = np.random.default_rng(0)
    feats = np.concatenate([rng.normal(0, 1, (300, 3)), rng.normal(4, 1, (300, 3)), rng.uniform(-4, 8, (150, 3))])
    pos = rng.normal(size=(750, 3))
    for min_samples, expected_noise in ((5, 112), (10, 129)):
        kwargs = dict(min_cluster_size=20, min_samples=min_samples, spatial_refine=False)
        a = cluster_instances(feats, pos, config=ClusteringConfig(backend="sklearn", **kwargs)).labels
        b = cluster_instances(feats, pos, config=ClusteringConfig(backend="hdbscan", **kwargs)).labels
        assert int((b == -1).sum()) == expected_noise
        assert torch.equal(a, b)


def test_reduction_agrees_with_direct_path_and_is_deterministic():
    feats, pos, gt = make_blobs(per_object=1000, num_noise=200, seed=2)
    rng = np.random.default_rng(3)
    opacities = rng.uniform(0.0, 1.0, size=gt.shape[0])  # ~5 % below min_opacity: left out of the subsample
    direct = cluster_instances(feats, pos, opacities, ClusteringConfig(max_points=10**9))
    config = ClusteringConfig(max_points=2500, assign_references=1500, seed=7)
    reduced = cluster_instances(feats, pos, opacities, config)
    assert direct.num_clustered == gt.shape[0] and reduced.num_clustered == 2500
    assert reduced.num_instances == 6
    # Noise counted as one more class: the two labellings agree on the partition.
    assert adjusted_rand_score(direct.labels.numpy(), reduced.labels.numpy()) >= 0.95
    objects = gt >= 0
    assert adjusted_rand_score(gt[objects], reduced.labels.numpy()[objects]) > 0.95
    # Gaussians left out of the subsample (transparent ones included) still get their object's label.
    transparent = (opacities < config.min_opacity) & objects
    assert (reduced.labels.numpy()[transparent] >= 0).mean() > 0.9
    again = cluster_instances(feats, pos, opacities, config)
    assert torch.equal(reduced.labels, again.labels)
    assert torch.equal(reduced.semantic_labels, again.semantic_labels)


def test_too_few_points_is_all_noise():
    result = cluster_instances(np.zeros((10, 8)), np.zeros((10, 3)))
    assert result.num_instances == 0 and bool((result.labels == -1).all())
    empty = cluster_instances(np.zeros((0, 8)), np.zeros((0, 3)))
    assert empty.labels.shape == (0,) and empty.num_instances == 0


def test_bad_inputs_raise_one_clear_error():
    feats = np.zeros((100, 8))
    with pytest.raises(ClusteringInputError, match=r"positions.*\[N, 3\]"):
        cluster_instances(feats, np.zeros((99, 3)))
    with pytest.raises(ClusteringInputError, match="sigmoid"):
        cluster_instances(feats, np.zeros((100, 3)), opacities=np.full(100, -3.0))
    with pytest.raises(ClusteringInputError, match="NaN"):
        bad = feats.copy()
        bad[3, 2] = np.nan
        cluster_instances(bad, np.zeros((100, 3)))
    with pytest.raises(ClusteringInputError, match="unknown backend"):
        cluster_instances(feats, np.zeros((100, 3)), config=ClusteringConfig(backend="faiss"))  # type: ignore[arg-type]


def test_relabel_by_first_index():
    labels = np.array([7, 7, -1, 3, 9, 3, -1, 7])
    np.testing.assert_array_equal(relabel_by_first_index(labels), [0, 0, -1, 1, 2, 1, -1, 0])


def test_nearest_neighbors_matches_brute_force():
    rng = np.random.default_rng(4)
    refs = rng.normal(size=(300, 5))
    queries = rng.normal(size=(200, 5))
    dist = np.linalg.norm(queries[:, None] - refs[None], axis=-1)
    idx, d = nearest_neighbors(queries, refs)
    np.testing.assert_array_equal(idx, dist.argmin(1))
    np.testing.assert_allclose(d, dist.min(1), rtol=1e-10)
    cut = float(np.median(dist.min(1)))
    idx_cut, _ = nearest_neighbors(queries, refs, max_distance=cut)
    np.testing.assert_array_equal(idx_cut, np.where(dist.min(1) <= cut, dist.argmin(1), -1))


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_matmul_nearest_neighbors_equal_the_kd_tree(offset):
    """The GPU path's GEMM expansion (run here on CPU tensors) returns the KD-tree's exact answers, also far from
    the origin, where the float32 expansion loses every digit of small distances."""
    rng = np.random.default_rng(6)
    refs = rng.normal(size=(5000, 8)) * 3.0 + offset
    queries = np.concatenate([refs[rng.integers(0, 5000, 700)] + rng.normal(scale=1e-4, size=(700, 8)),
                              rng.normal(size=(300, 8)) * 3.0 + offset])  # fmt: skip
    idx_tree, d_tree = nearest_neighbors(queries, refs, method="kdtree")
    idx_mm, d_mm = nearest_neighbors(torch.from_numpy(queries), torch.from_numpy(refs), method="matmul",
                                     chunk_elements=1 << 20)  # several chunks  # fmt: skip
    np.testing.assert_array_equal(idx_mm, idx_tree)
    np.testing.assert_allclose(d_mm, d_tree, rtol=1e-9, atol=1e-12)
    cut = float(np.median(d_tree))
    idx_cut, d_cut = nearest_neighbors(torch.from_numpy(queries), torch.from_numpy(refs), max_distance=cut,
                                       method="matmul")  # fmt: skip
    np.testing.assert_array_equal(idx_cut, np.where(d_tree <= cut, idx_tree, -1))
    assert np.isinf(d_cut[idx_cut < 0]).all()
    with pytest.raises(ClusteringInputError, match="unknown method 'faiss'"):
        nearest_neighbors(queries, refs, method="faiss")  # type: ignore[arg-type]


def test_matmul_nearest_neighbors_with_duplicated_references_searches_exhaustively():
    """Eight or more equidistant candidates leave the expansion unsure; those rows are searched by differences
    and still get the exact nearest distance (which of the equidistant references is an arbitrary choice)."""
    rng = np.random.default_rng(7)
    base = rng.normal(size=(50, 4))
    refs = np.concatenate([np.repeat(base[:5], 12, axis=0), base[5:]])  # 5 points repeated 12 times
    queries = np.concatenate([base[:5] + 1e-6, rng.normal(size=(40, 4))])
    idx_tree, d_tree = nearest_neighbors(queries, refs, method="kdtree")
    idx_mm, d_mm = nearest_neighbors(torch.from_numpy(queries), torch.from_numpy(refs), method="matmul")
    np.testing.assert_allclose(d_mm, d_tree, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(refs[idx_mm], refs[idx_tree])  # same point, maybe another copy of it


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_paths_match_cpu():
    rng = np.random.default_rng(5)
    refs = rng.normal(size=(3000, 8)) * 50.0 + 1000.0  # far from the origin: the matmul expansion would be inexact
    queries = refs[rng.integers(0, 3000, 500)] + rng.normal(scale=1e-3, size=(500, 8))
    idx_cpu, _ = nearest_neighbors(queries, refs)
    idx_gpu, _ = nearest_neighbors(torch.from_numpy(queries).float().cuda(), torch.from_numpy(refs).float().cuda())
    np.testing.assert_array_equal(idx_cpu, idx_gpu)

    feats, pos, _ = make_blobs(per_object=1000, num_noise=200, seed=2)
    config = ClusteringConfig(max_points=2500, assign_references=2500, backend="sklearn")
    cpu = cluster_instances(feats, pos, None, config)
    gpu = cluster_instances(torch.from_numpy(feats).float().cuda(), torch.from_numpy(pos).float().cuda(), None, config)
    assert gpu.labels.is_cuda
    assert adjusted_rand_score(cpu.labels.numpy(), gpu.labels.cpu().numpy()) > 0.99


def test_small_spatial_pieces_become_noise(blobs):
    feats, pos, gt = blobs
    # A 15-Gaussian sliver with object 0's features, far from it in 3D: stage 2 makes it a piece of its own.
    rng = np.random.default_rng(1)
    sliver_feats = feats[gt == 0][:15] + 0.01 * rng.normal(size=(15, 8))
    sliver_pos = np.array([30.0, 30.0, 30.0]) + 0.1 * rng.normal(size=(15, 3))
    feats2, pos2 = np.concatenate([feats, sliver_feats]), np.concatenate([pos, sliver_pos])
    kept = cluster_instances(feats2, pos2, config=ClusteringConfig(min_instance_size=0, min_instance_fraction=0.0))
    kept = kept.labels.numpy()
    dropped = cluster_instances(feats2, pos2, config=ClusteringConfig(min_instance_size=25)).labels.numpy()
    sliver = slice(len(feats), None)
    assert len(set(kept[sliver]) - {-1}) == 1 and set(kept[sliver]).isdisjoint(set(kept[: len(feats)]))
    assert (dropped[sliver] == -1).all()
    # Everything else keeps its partition (labels renumbered, same grouping).
    assert adjusted_rand_score(kept[: len(feats)], dropped[: len(feats)]) == 1.0


def test_stage1_on_an_opacity_weighted_sample_finds_the_same_clusters():
    feats, pos, gt = make_blobs(per_object=1500, num_noise=300, seed=4)
    rng = np.random.default_rng(5)
    opacities = rng.uniform(0.0, 1.0, size=gt.shape[0])
    full = cluster_instances(feats, pos, opacities, ClusteringConfig(stage1_points=0))
    config = ClusteringConfig(stage1_points=1500, seed=3)
    sampled = cluster_instances(feats, pos, opacities, config)
    assert full.num_clustered == sampled.num_clustered == gt.shape[0]  # stage 2 still sees every Gaussian
    assert "assign_features" in sampled.timings and "assign_features" not in full.timings
    assert sampled.num_semantic == full.num_semantic == 5 and sampled.num_instances == full.num_instances == 6
    objects = gt >= 0
    # every object Gaussian gets the stage-1 cluster and the instance it gets from HDBSCAN over all of them
    assert adjusted_rand_score(full.semantic_labels.numpy()[objects], sampled.semantic_labels.numpy()[objects]) == 1.0
    assert adjusted_rand_score(gt[objects], sampled.labels.numpy()[objects]) > 0.99
    assert adjusted_rand_score(full.labels.numpy(), sampled.labels.numpy()) > 0.97
    again = cluster_instances(feats, pos, opacities, config)
    assert torch.equal(sampled.labels, again.labels)


def test_stage1_sample_prefers_opaque_gaussians():
    from ilov3splat_ns.clustering.two_stage import _stage1_indices

    opacities = np.where(np.arange(20000) < 10000, 0.02, 0.98)
    picked = _stage1_indices(np.arange(20000), opacities, ClusteringConfig(stage1_points=2000), "hdbscan")
    assert picked.shape == (2000,) and np.all(np.diff(picked) > 0)
    # P(transparent) per draw is 0.02 / (0.02 + 0.98) while both halves last: about 2 % of the sample
    assert (picked < 10000).mean() < 0.05


def _ball(rng, centre, radius: float, count: int) -> np.ndarray:
    """[count, 3] uniform in a ball."""
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return np.asarray(centre, dtype=np.float64) + radius * direction * rng.random((count, 1)) ** (1 / 3)


def fragment_scene(seed: int = 0):
    """features [N, 8], positions [N, 3], part [N] of five parts (feature blob, centre, radius, Gaussians):

    0 an object (blob 0, r 1 at the origin, 800); 1 a fragment of it: its features, a 40-Gaussian piece whose gap
    to the object (~0.4) exceeds the DBSCAN radius (~0.3), so stage 2 makes it an instance of its own; 2 a genuine
    small object touching 0 (120 Gaussians, its own features); 3 an object (blob 2, 800) and 4 a like one beside it
    (same features, same size, the same ~0.4 gap).
    """
    rng = np.random.default_rng(seed)
    blobs = rng.normal(scale=3.0, size=(3, 8))
    parts = [(0, (0, 0, 0), 1.0, 800), (0, (1.7, 0, 0), 0.35, 40), (1, (-1.45, 0, 0), 0.45, 120),
             (2, (0, 6, 0), 1.0, 800), (2, (2.45, 6, 0), 1.0, 800)]  # fmt: skip
    feats = [blobs[f] + 0.1 * rng.normal(size=(n, 8)) for f, _, _, n in parts]
    pos = [_ball(rng, c, r, n) for _, c, r, n in parts]
    part = np.concatenate([np.full(n, k) for k, (_, _, _, n) in enumerate(parts)])
    return np.concatenate(feats), np.concatenate(pos), part


def test_a_fragment_merges_into_its_object_and_a_small_object_stays():
    feats, pos, part = fragment_scene()
    before = cluster_instances(feats, pos, config=ClusteringConfig(merge_fragments=False, min_instance_fraction=0.0))
    after = cluster_instances(feats, pos, config=ClusteringConfig())
    b, a = before.labels.numpy(), after.labels.numpy()
    # Before: five instances, one per part (the fragment is an instance: "how many?" would count it).
    assert before.num_instances == 5
    assert all(len(set(b[part == k])) == 1 for k in range(5)) and len({b[part == k][0] for k in range(5)}) == 5
    # After: the fragment is part of its object; the small touching object (other features) and the like object
    # beside the other one (same features but as heavy) stay instances of their own.
    assert after.num_instances == 4
    assert set(a[part == 1]) == set(a[part == 0]) and len(set(a[part == 0])) == 1
    assert len({a[part == k][0] for k in (0, 2, 3, 4)}) == 4 and (a >= 0).all()
    assert after.counts.numpy()[a[0]] == 840 and "fragments" in after.timings


def test_fragment_rules_one_at_a_time():
    feats, pos, part = fragment_scene()
    labels = part.copy()
    mass = np.bincount(labels).astype(np.float64)
    reach = np.full(5, 0.3)
    config = ClusteringConfig()
    np.testing.assert_array_equal(fragment_parents(feats, pos, labels, mass, reach, config), [0, 0, 2, 3, 4])
    # 3D: out of reach (fragment_reach x radius below the ~0.4 gap) nothing merges.
    np.testing.assert_array_equal(fragment_parents(feats, pos, labels, mass, np.full(5, 0.1), config), np.arange(5))
    # Features: the fragment with the small object's features does not merge into the object it touches.
    moved = feats.copy()
    moved[part == 1] = feats[part == 2][:40]
    np.testing.assert_array_equal(fragment_parents(moved, pos, labels, mass, reach, config), np.arange(5))
    # Mass: a fragment as heavy as half its object is not a fragment.
    heavy = mass.copy()
    heavy[1] = 400.0
    np.testing.assert_array_equal(fragment_parents(feats, pos, labels, heavy, reach, config), np.arange(5))
    # Chains end in the heaviest instance: 1 -> 2 -> 0 when 2 has 0's features and touches it.
    chain_feats, chain_pos = feats.copy(), pos.copy()
    chain_feats[part == 2] = feats[part == 0][:120]
    chain_pos[part == 1] += np.array([-3.15, 0.0, 0.0])  # moved into the small object, far from 0
    np.testing.assert_array_equal(fragment_parents(chain_feats, chain_pos, labels, mass, reach, config),
                                  [0, 0, 0, 3, 4])  # fmt: skip


def test_instances_below_a_share_of_the_median_become_noise():
    feats, pos, part = fragment_scene()
    far = pos.copy()
    far[part == 1] += np.array([0.0, 0.0, 20.0])  # the fragment far from everything: nothing to merge into
    config = ClusteringConfig(min_instance_fraction=0.06)  # 40 < 0.06 x 800 (the median), 120 is not
    labels = cluster_instances(feats, far, config=config).labels.numpy()
    assert (labels[part == 1] == -1).all() and (labels[part != 1] >= 0).all()
    # opacity mass, not the count: the small object's Gaussians nearly transparent, it falls below the floor too
    opacities = np.where(part == 2, 0.02, 0.9)
    labels = cluster_instances(feats, far, opacities, config).labels.numpy()
    assert (labels[(part == 1) | (part == 2)] == -1).all() and (labels[(part != 1) & (part != 2)] >= 0).all()
    kept = cluster_instances(feats, far, config=ClusteringConfig(min_instance_fraction=0.0)).labels.numpy()
    assert len(set(kept[part == 1])) == 1 and kept[part == 1][0] >= 0
