"""A clustering made during training follows the Gaussians through densification (gsplat's duplicate, split and
prune, as splatfacto's DefaultStrategy calls them): the model's lineage in closed form, the saved result's
`InstanceLabels.follow`, a live `TrainedRun`'s clusterings, and a clustering computed in the background while the
Gaussians changed."""

from __future__ import annotations

from types import SimpleNamespace

import torch
from gsplat.strategy.ops import duplicate, remove, split
from joint_models import small_joint_model

from ilov3splat_ns.clustering.saved import InstanceLabels
from ilov3splat_ns.clustering.two_stage import ClusteringConfig


def _optimizers(model) -> dict:
    return {name: torch.optim.Adam([param], lr=1e-3) for name, param in model.gauss_params.items()}


def _mask(n: int, *indices: int) -> torch.Tensor:
    mask = torch.zeros(n, dtype=torch.bool)
    mask[list(indices)] = True
    return mask


def _densify(model, optimizers, dup: int, splits: int, prune: int) -> None:
    """One refinement as DefaultStrategy does it: duplicate, then split, then prune (indices of that moment)."""
    params, state = model.gauss_params, model.strategy_state
    duplicate(params, optimizers, state, _mask(model.num_points, dup))
    split(params, optimizers, state, _mask(model.num_points, splits))
    remove(params, optimizers, state, _mask(model.num_points, prune))


def test_lineage_follows_duplicate_split_and_prune() -> None:
    model = small_joint_model("cpu", stride=1)
    optimizers = _optimizers(model)
    before = model.instance_features.detach().clone()
    model.start_lineage("t")
    assert model.follow_lineage("t") is None  # nothing changed yet
    _densify(model, optimizers, dup=3, splits=7, prune=0)
    # 150 Gaussians: duplicate 3 -> [0..149, 3]; split 7 -> the rest, then 7's two children; prune the first (0).
    expected = torch.tensor(list(range(1, 7)) + list(range(8, 150)) + [3, 7, 7])
    lineage = model.follow_lineage("t")
    assert torch.equal(lineage, expected) and model.num_points == 151
    # every current Gaussian carries its ancestor's instance feature (duplicate and split copy it)
    assert torch.equal(model.instance_features.detach(), before[expected])
    assert model.follow_lineage("t") is None  # restarted from the current Gaussians
    remove(model.gauss_params, optimizers, model.strategy_state, _mask(151, 0, 150))
    assert torch.equal(model.follow_lineage("t"), torch.arange(1, 150))
    model.stop_lineage("t")
    assert model.follow_lineage("t") is None and not any(
        k.startswith("ilov3splat_lineage") for k in model.strategy_state
    )


def test_instance_labels_follow_recounts_and_reboxes() -> None:
    labels = torch.tensor([0, 0, 1, 1, -1])
    result = InstanceLabels(labels=labels, semantic_labels=labels.clone(), instance_semantic=torch.tensor([0, 1]),
                            counts=torch.tensor([2, 2]), centroids=torch.tensor([[1.0, 0, 0], [0, 2, 0]]),
                            bbox_min=torch.tensor([[0.0, 0, 0], [0, 1, 0]]),
                            bbox_max=torch.tensor([[2.0, 0, 0], [0, 3, 0]]), spatial_eps=None, backend="test",
                            num_clustered=5)  # fmt: skip
    # Gaussian 1 pruned, 3 split into two, 4 (noise) kept: the current means of those five.
    lineage = torch.tensor([0, 2, 4, 3, 3])
    now = torch.tensor([[0.0, 0, 0], [0, 1, 0], [9, 9, 9], [0, 4, 0], [0, 2, 0]])
    followed = result.follow(lineage, now)
    assert followed.labels.tolist() == [0, 1, -1, 1, 1] and followed.semantic_labels.tolist() == [0, 1, -1, 1, 1]
    assert followed.counts.tolist() == [1, 3]
    assert torch.allclose(followed.centroids, torch.tensor([[0.0, 0, 0], [0, 7 / 3, 0]]))
    assert followed.bbox_min.tolist() == [[0, 0, 0], [0, 1, 0]] and followed.bbox_max.tolist() == [[0, 0, 0], [0, 4, 0]]
    # an instance left without Gaussians keeps its id, its count drops to 0
    gone = result.follow(torch.tensor([2, 4]), now[[1, 2]])
    assert gone.counts.tolist() == [0, 1] and gone.centroids[0].tolist() == [1.0, 0, 0] and gone.num_instances == 2


def _live_run(model):
    from ilov3splat_ns.trained_run import TrainedRun

    return TrainedRun(SimpleNamespace(model=model))


CLUSTERING = ClusteringConfig(min_cluster_size=5, min_instance_size=3)
"""Small clusters for 150 Gaussians."""


def test_live_run_clustering_follows_densification() -> None:
    model = small_joint_model("cpu", stride=1)
    optimizers = _optimizers(model)
    with torch.no_grad():  # three well-separated feature groups, so that the clustering finds instances
        model.gauss_params["instance_features"][:] = torch.eye(8)[torch.arange(150) % 3] * 5
    run = _live_run(model)
    changes = []
    run.follow_densification(changes.append)
    before = run.clustering(CLUSTERING)
    assert before.num_instances >= 3 and before.labels.shape[0] == 150
    _densify(model, optimizers, dup=3, splits=7, prune=0)
    after = run.clustering(CLUSTERING)  # the same clustering (not re-run), on the current Gaussians
    expected = torch.tensor(list(range(1, 7)) + list(range(8, 150)) + [3, 7, 7])
    assert after.labels.shape[0] == model.num_points == 151
    assert torch.equal(after.labels, before.labels[expected]) and torch.equal(changes[0], expected)
    assert int(after.counts.sum()) == int((after.labels >= 0).sum())
    assert not run.follow_gaussians()  # nothing changed since


def test_background_clustering_installs_on_the_current_gaussians() -> None:
    model = small_joint_model("cpu", stride=1)
    optimizers = _optimizers(model)
    with torch.no_grad():
        model.gauss_params["instance_features"][:] = torch.eye(8)[torch.arange(150) % 3] * 5
    run = _live_run(model)
    run.follow_densification()
    job = run.begin_clustering(CLUSTERING)
    _densify(model, optimizers, dup=3, splits=7, prune=0)  # training goes on while the job computes
    with torch.no_grad():
        model.gauss_params["instance_features"].zero_()  # the snapshot, not the model, is clustered
    computed = job.compute()
    installed = run.finish_clustering(job)
    expected = torch.tensor(list(range(1, 7)) + list(range(8, 150)) + [3, 7, 7])
    assert torch.equal(installed.labels, computed.labels[expected]) and computed.labels.shape[0] == 150
    assert run.clustering(CLUSTERING) is installed  # held for the next query
    # the job's lineage is dropped once installed: only the run's own one is carried through densification
    assert [k for k in model.strategy_state if k.startswith("ilov3splat_lineage:")] == [
        f"ilov3splat_lineage:{run._lineage}"
    ]
