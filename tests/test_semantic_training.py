"""The joint model trained on a synthetic scene with oracle supervision (CPU), then decoded and queried.

The session's demo-size run (conftest's `semantic_run`, recipe runs.SEMANTIC: a few minutes on 2 cores); every test
reads it. Thresholds are the issues' acceptance bars; the values reached are printed (run pytest with -s to see them).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import runs
import torch

from ilov3splat_ns.evaluation.cli import EvalInstancesConfig, EvalSelectionConfig, eval_instances, eval_selection
from ilov3splat_ns.formats.ground_truth import load_ground_truth
from ilov3splat_ns.query.scene_query import QueryError, answer_queries
from ilov3splat_ns.query_cli import QueryConfig, run_query
from ilov3splat_ns.trained_run import RunError, TrainedRun

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained(semantic_run: Path) -> TrainedRun:
    return TrainedRun.load(semantic_run)


def _gt_views(run: TrainedRun):
    gt = load_ground_truth(run.scene_dir, require_points=False)
    return gt, [(stem, camera, gt.instance_map(stem)) for stem, camera in run.eval_views()]


def test_rendered_instance_features_separate_instances(trained: TrainedRun) -> None:
    gt, views = _gt_views(trained)
    features = trained.instance_features
    intra, prototypes = [], {}
    for _, camera, instance_map in views:
        rendered, _ = trained.render(camera, features)
        instance_map = torch.from_numpy(instance_map.astype(np.int64))
        for instance_id in gt.instance_ids:
            pixels = rendered[instance_map == instance_id]
            if len(pixels) < 5:
                continue
            prototype = pixels.mean(dim=0)
            intra.append((pixels - prototype).norm(dim=-1).mean())
            prototypes.setdefault(instance_id, []).append(prototype)
    centres = torch.stack([torch.stack(p).mean(dim=0) for p in prototypes.values()])
    inter = torch.pdist(centres).mean()
    ratio = float(torch.stack(intra).mean() / inter)
    print(f"instance features: mean intra-instance distance / mean inter-prototype distance = {ratio:.3f}")
    assert len(prototypes) >= 4
    assert ratio < 0.35


def test_decoded_language_matches_category_embedding(trained: TrainedRun) -> None:
    gt, views = _gt_views(trained)
    encoder = trained.text_encoder()
    codes = trained.language_codes()
    cosines = []
    for _, camera, instance_map in views:
        rendered, alpha = trained.render(camera, codes)
        for instance_id in gt.instance_ids:
            mask = torch.from_numpy(instance_map == instance_id) & (alpha[..., 0] > 0.5)
            if mask.sum() == 0:
                continue
            decoded = trained.decode_language(rendered[mask], 0.05)
            target = encoder.encode_text([gt.instance_categories[instance_id]])[0]
            cosines.append(decoded @ target)
    mean_cosine = float(torch.cat(cosines).mean())
    print(f"decoded language map at GT pixels: mean cosine with the category embedding = {mean_cosine:.3f}")
    assert mean_cosine >= 0.8


def test_same_category_instances_stay_apart_and_selection_is_accurate(trained: TrainedRun, tmp_path: Path) -> None:
    gt = load_ground_truth(trained.scene_dir, require_points=False)
    results = answer_queries(trained, list(gt.categories))
    for category, result in zip(gt.categories, results):
        assert not result.selection.is_empty, category
    red = results[list(gt.categories).index("red ball")]
    print("red ball instances:", [(i.id, int(i.gaussian_indices.numel())) for i in red.selection.instances])
    centroids = torch.stack([i.centroid for i in red.selection.instances if i.gaussian_indices.numel() >= 100])
    assert len(centroids) == 2, "the two red balls are two instances"
    selection = eval_selection(EvalSelectionConfig(load_config=trained.config_path, output_path=tmp_path / "s.json"))
    print("text selection IoU per category:", selection["per_category"])
    assert min(selection["per_category"].values()) >= 0.7


def test_instance_segmentation_against_gt_points(trained: TrainedRun, tmp_path: Path) -> None:
    results = eval_instances(EvalInstancesConfig(load_config=trained.config_path, output_path=tmp_path / "i.json",
                                                 write_renders=False))  # fmt: skip
    print(f"instance segmentation vs gt_points: mIoU {results['miou']:.3f}, mAcc@0.25 {results['macc']:.3f}")
    assert results["miou"] >= 0.7


def test_query_bad_inputs(trained: TrainedRun, tmp_path: Path) -> None:
    with pytest.raises(QueryError, match="empty query"):
        answer_queries(trained, ["  "])
    assert answer_queries(trained, ["purple elephant"])[0].selection.is_empty  # no match: empty, not an error
    with pytest.raises(RunError, match="no such file"):
        TrainedRun.load(tmp_path / "missing" / "config.yml")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.yml").write_text("")
    with pytest.raises(RunError, match="no checkpoint"):
        TrainedRun.load(tmp_path / "run" / "config.yml")
    model = trained.pipeline.model
    model.semantic_heads, heads = None, model.semantic_heads
    try:
        with pytest.raises(RunError, match="no semantic heads"):
            TrainedRun(trained.pipeline, trained.checkpoint, trained.config_path)
    finally:
        model.semantic_heads = heads


def test_query_cli_writes_masks_ply_and_summary(trained: TrainedRun, tmp_path: Path, capsys) -> None:
    from ilov3splat_ns.query.export import read_gaussians_ply

    out = tmp_path / "q"
    args = ["--load-config", trained.config_path, "--output-dir", out, "blue box", "purple elephant"]
    code = runs.console(run_query, QueryConfig, *args)
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr[-2000:]
    assert "'purple elephant': no match" in stdout
    summary = json.loads((out / "summary.json").read_text())
    box, absent = summary["queries"]
    assert box["matched"] and not absent["matched"]
    ply = read_gaussians_ply(out / "blue_box.ply")
    assert len(ply["means"]) == sum(i["num_gaussians"] for i in box["instances"])
    masks = sorted((out / "blue_box").glob("*.png"))
    assert len(masks) == len(trained.eval_views())
    code = runs.console(run_query, QueryConfig, *args[:-2], "")
    stderr = capsys.readouterr().err
    assert code == 2 and "empty query" in stderr and "Traceback" not in stderr


def test_viewer_panel_selection_matches_the_ground_truth(trained: TrainedRun) -> None:
    """The viewer panel on the trained demo-size scene: relevancy in [0, 1], the highlighted pixels of `selection`
    against the ground-truth mask of the queried category (IoU >= 0.7), RGB restored exactly by Clear."""
    from ilov3splat_ns.evaluation.metrics import mask_iou
    from ilov3splat_ns.viewer.outputs import highlighted_pixels

    gt, views = _gt_views(trained)
    model, panel = trained.pipeline.model, trained.pipeline.Ilov3Splat
    panel.attach(trained)
    plain = {stem: model.get_outputs_for_camera(camera)["rgb"] for stem, camera, _ in views}
    ious = []
    for category in gt.categories:
        panel._elements["query"].value = category
        panel.update_query()
        for stem, camera, instance_map in views:
            target = np.isin(instance_map, gt.instances_of_category(category))
            if not target.any():
                continue
            outputs = model.get_outputs_for_camera(camera)
            assert 0.0 <= float(outputs["relevancy"].min()) and float(outputs["relevancy"].max()) <= 1.0
            ious.append(mask_iou(highlighted_pixels(outputs["selection"], outputs["rgb"]).cpu().numpy(), target))
    panel.clear()
    for stem, camera, _ in views:
        outputs = model.get_outputs_for_camera(camera)
        assert "selection" not in outputs and torch.equal(outputs["rgb"], plain[stem])
    print(f"viewer selection vs GT masks: mean IoU {np.mean(ious):.3f} over {len(ious)} (view, category) pairs")
    assert np.mean(ious) >= 0.7


def test_open_vocabulary_queries(trained: TrainedRun) -> None:
    # The demo's queries beyond the exact category names (the oracle encoder's compositional embeddings).
    ball, red_ball, table, banana = answer_queries(trained, ["ball", "red ball", "table", "a banana"])
    big = [i for i in ball.selection.instances if i.gaussian_indices.numel() >= 100]
    print("ball:", [(i.id, int(i.gaussian_indices.numel()), round(i.score, 3)) for i in ball.selection.instances])
    assert len(big) == 2, "'ball' finds both red balls"
    red_ids = {i.id for i in red_ball.selection.instances if i.gaussian_indices.numel() >= 100}
    assert {i.id for i in big} == red_ids  # the scene's only balls are the red ones
    assert banana.selection.is_empty, "'a banana' finds nothing"
    # "table" keeps the table alone (the oracle's canonical negatives are generic, so the relevancy of objects whose
    # decoded embedding holds some table does not saturate).
    gt = load_ground_truth(trained.scene_dir)
    assert len(table.selection.instances) == 1, [(i.id, round(i.score, 3)) for i in table.selection.instances]
    top = table.selection.instances[0]
    means = trained.gaussians_in_scene_frame()[top.gaussian_indices.cpu().numpy()]
    nearest = np.argmin(((means[:, None, :] - gt.points[None, ::20, :]) ** 2).sum(-1), axis=1)
    assert float(np.mean(gt.point_instance[::20][nearest] == 0)) >= 0.9, "the best 'table' instance is the table"
