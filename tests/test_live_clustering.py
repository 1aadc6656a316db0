"""A clustering made during training follows the Gaussians through densification (gsplat's duplicate, split and
prune, as splatfacto's DefaultStrategy calls them): the model's lineage in closed form, the saved result's
`InstanceLabels.follow`, a live `TrainedRun`'s clusterings, and a clustering computed in the background while the
Gaussians changed."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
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


# ----------------------------------------------------------------------------------------------------------------
# The panel during a live training (tests/runs.py: LIVE), driven through its elements as the viewer drives them


class _Driver:
    """A training callback (after every iteration, on the training thread, as the viewer's renders see the model):
    types a query, waits for the answer while training goes on, checks it after the next densification, presses
    Cluster instances, checks the new answer, waits for the panel to cluster and answer again by itself (its refresh
    after `live_refresh_steps`), then stops training."""

    def __init__(self, trainer, panel, query_step: int) -> None:
        self.trainer, self.panel, self.query_step = trainer, panel, query_step
        self.model = trainer.pipeline.model
        self.phase = "wait to type"
        self.log = []  # (step, phase, detail)

    def _type(self, name: str, value) -> None:
        element = self.panel._elements[name]
        element.value = value
        element.cb_hook(element)  # what viser calls on an edit: the panel's callback, here without a browser

    def _press(self, name: str) -> None:
        element = self.panel._elements[name]
        element.cb_hook(element)

    def _answered(self) -> bool:
        return self.panel.idle(timeout=0) and bool(self.panel._results)

    def __call__(self, step: int) -> None:
        panel, model = self.panel, self.model
        if self.phase == "wait to type" and step >= self.query_step:
            self._type("min_score", 0.0)  # keep the best instance whatever its score: a 30-step run is no oracle
            self._type("query", "table")
            self.typed_at, self.phase = step, "typed"
        elif self.phase == "typed" and self._answered():
            run = panel._run
            self.answer = _answer_state(panel)
            # on the current Gaussians, and exactly the Gaussians of the answered instances
            assert torch.equal(self.answer["mask"], torch.isin(self.answer["labels"], torch.tensor(self.answer["ids"])))
            assert self.answer["labels"].shape[0] == model.num_points == self.answer["mask"].shape[0]
            assert self.answer["ids"], panel._get("status")  # an instance to follow
            model.start_lineage("test")
            self.answered_at, self.first_clustering, self.phase = step, panel._clustered_step, "answered"
            self.log.append((step, "answered", run.num_gaussians))
        elif self.phase == "answered":
            lineage = model.follow_lineage("test")
            if lineage is None:
                return  # no densification yet
            now = _answer_state(panel)
            assert now["labels"].shape[0] == model.num_points == now["mask"].shape[0] != 0
            assert torch.equal(now["labels"], self.answer["labels"][lineage])  # the same clustering, followed
            assert torch.equal(now["mask"], self.answer["mask"][lineage])  # the answer's Gaussians: the object's
            assert torch.equal(now["mask"], torch.isin(now["labels"], torch.tensor(now["ids"])))
            assert now["ids"] == self.answer["ids"] and now["mask"].any()
            _, camera = panel._run.eval_views()[0]
            model.eval()  # as the viewer renders (holding the train lock)
            try:
                outputs = model.get_outputs_for_camera(camera)
            finally:
                model.train()
            assert "selection" in outputs and "changed since" not in panel._get("status"), panel._get("status")
            self.densified_at, self.phase = step, "followed"
            self.log.append((step, "followed", model.num_points))
            self._press("cluster")
        elif self.phase == "followed" and self.panel.idle(timeout=0) and panel._clustered_step != self.first_clustering:
            assert panel._clustered_step > self.first_clustering and self._answered()
            now = _answer_state(panel)
            assert now["labels"].shape[0] == model.num_points == now["mask"].shape[0]
            assert f"clustering of step {panel._clustered_step}" in panel._get("status"), panel._get("status")
            self.reclustered_at, self.manual_clustering, self.phase = step, panel._clustered_step, "refresh"
            # No press from here on: the answered query's clustering is made again once it is 10 steps old
            panel.live_refresh_steps, panel.live_refresh_seconds = 10, 0.0
        elif self.phase == "refresh" and self.panel.idle(timeout=0) and panel._clustered_step > self.manual_clustering:
            assert panel._clustered_step - self.manual_clustering >= 10 and self._answered()
            now = _answer_state(panel)
            assert now["labels"].shape[0] == model.num_points == now["mask"].shape[0]
            assert torch.equal(now["mask"], torch.isin(now["labels"], torch.tensor(now["ids"])))
            assert f"clustering of step {panel._clustered_step}" in panel._get("status"), panel._get("status")
            self.refreshed_at, self.phase = step, "done"
            self.trainer.stop_training = True


def _answer_state(panel) -> dict:
    from ilov3splat_ns.clustering.two_stage import ClusteringConfig

    result = panel._results[0]
    return {"labels": panel._run.clustering(ClusteringConfig()).labels.clone(), "mask": result.selection.mask.clone(),
            "ids": [i.id for i in result.selection.instances]}  # fmt: skip


@pytest.mark.slow
def test_panel_answers_during_training_and_follows_densification(small_scene, tmp_path) -> None:
    import runs
    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation

    trainer = runs.live_trainer(runs.trainer_config(runs.LIVE, small_scene, tmp_path, experiment="live"))
    pipeline = trainer.pipeline
    panel = pipeline.Ilov3Splat
    # what nerfstudio's viewer hands its controls (no browser, no server): the live pipeline, its trainer and lock
    viewer = SimpleNamespace(pipeline=pipeline, trainer=trainer, train_lock=trainer.train_lock, viser_server=None,
                             log_filename=trainer.base_dir / "viewer_log.txt", step=0)  # fmt: skip
    panel.viewer_control._setup(viewer)
    driver = _Driver(trainer, panel, query_step=30)
    trainer.callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], driver))
    with runs.restoring_writers():
        trainer.train()
    assert driver.phase == "done", (driver.phase, driver.log)
    print(f"typed at step {driver.typed_at}, answered at {driver.answered_at}, followed at {driver.densified_at}, "
          f"re-clustered at {driver.reclustered_at}, refreshed at {driver.refreshed_at}; {driver.log}")  # fmt: skip
