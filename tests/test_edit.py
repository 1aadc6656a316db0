"""Editing a scene by name (`ilov3splat-edit`, the viewer's Hide / Show only selection and Save edited scene): the
restricted clustering and the floaters in closed form; on the demo-size semantic run (ground-truth masks), removing
"red ball" clears its pixels and keeps the rest, "keep table" keeps the table only, the PLY equals ns-export's, the
edited run opens in eval_setup and ns-eval and answers "no match" for the removed object, and bad input is one line.
The numbers are in docs/usage.md (Editing) and docs/performance.md."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ilov3splat_ns.clustering.two_stage import ClusteringConfig, cluster_instances, restrict_instances

# ----------------------------------------------------------------------------------------------------------------
# Closed form (no training)


def _blobs(seed: int = 0):
    """Three well-separated feature blobs at three places, 40 Gaussians each, plus 6 noise-like outliers."""
    gen = np.random.default_rng(seed)
    centres = np.array([[0.0, 0, 0], [5, 0, 0], [0, 5, 0]])
    features = np.concatenate([gen.normal(c * 3, 0.05, (40, 3)) for c in centres])
    positions = np.concatenate([gen.normal(c, 0.1, (40, 3)) for c in centres])
    order = gen.permutation(120)  # interleaved, so that renumbering by first Gaussian matters
    return torch.from_numpy(features[order]), torch.from_numpy(positions[order])


def test_restricted_clustering_is_the_canonical_labelling_of_the_rest() -> None:
    features, positions = _blobs()
    config = ClusteringConfig(min_cluster_size=10, min_instance_size=5, backend="sklearn")
    full = cluster_instances(features, positions, config=config)
    assert full.num_instances == 3
    removed = full.labels == int(full.labels[0])  # the instance of the first Gaussian (id 0)
    keep = ~removed
    keep[5] = False  # and one Gaussian of another instance
    part = restrict_instances(full, keep, positions[keep])
    assert part.num_instances == 2 and part.labels.shape == (int(keep.sum()),)
    # The same partition as the source's labels on the rest, numbered 0.. by first remaining Gaussian.
    old = full.labels[keep].tolist()
    firsts = list(dict.fromkeys(x for x in old if x >= 0))
    assert part.labels.tolist() == [firsts.index(x) if x >= 0 else -1 for x in old]
    for new_id, old_id in enumerate(firsts):
        members = positions[keep][part.labels == new_id]
        assert int(part.counts[new_id]) == members.shape[0]
        assert torch.allclose(part.centroids[new_id].double(), members.mean(0), atol=1e-6)
        assert torch.equal(part.bbox_min[new_id], members.min(0).values.float())
        if bool(keep[full.labels == old_id].all()):  # an untouched instance: its summary exactly as saved
            assert torch.equal(part.centroids[new_id], full.centroids[old_id])
    # Stage-1 clusters renumbered the same way; each instance still in the stage-1 cluster of its Gaussians.
    stage1 = full.semantic_labels[keep].tolist()
    groups = list(dict.fromkeys(x for x in stage1 if x >= 0))
    assert part.semantic_labels.tolist() == [groups.index(x) if x >= 0 else -1 for x in stage1]
    valid = part.labels >= 0
    assert torch.equal(part.instance_semantic[part.labels[valid]], part.semantic_labels[valid])
    if full.spatial_eps is not None:
        assert part.spatial_eps.shape == (2,)


def test_floaters_are_noise_inside_a_removed_box_only() -> None:
    from ilov3splat_ns.clustering.saved import InstanceLabels
    from ilov3splat_ns.editing.scene_edit import floaters_in_boxes

    means = torch.tensor([[0.5, 0.5, 0.5], [1.05, 0.5, 0.5], [1.2, 0.5, 0.5], [0.5, 0.5, 0.5], [3.0, 3, 3]])
    labels = torch.tensor([-1, -1, -1, 1, -1])  # noise in the box, at its grown edge, outside; an instance; far
    box = InstanceLabels(labels=labels, semantic_labels=labels, instance_semantic=torch.tensor([0, 1]),
                         counts=torch.tensor([1, 1]), centroids=torch.zeros(2, 3),
                         bbox_min=torch.tensor([[0.0, 0, 0], [9, 9, 9]]), bbox_max=torch.tensor([[1.0, 1, 1], [9, 9, 9]]),
                         spatial_eps=None, backend="", num_clustered=5)  # fmt: skip
    assert floaters_in_boxes(means, labels, box, [0], margin=0.1).tolist() == [True, True, False, False, False]
    assert not floaters_in_boxes(means, labels, box, [1]).any()


def test_ns_export_rows_drop_non_finite_and_invisible() -> None:
    from ilov3splat_ns.query.export import ns_export_rows

    opacities = torch.tensor([0.0, -5.6, -5.5, 2.0])
    means = torch.tensor([[0.0, 0, 0], [0, 0, 0], [0, 0, 0], [float("nan"), 0, 0]])
    assert ns_export_rows({"opacities": opacities, "means": means, "sh_rest": None}).tolist() == [
        True, False, True, False]  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# On the demo-size semantic run (tests/runs.py: SEMANTIC)

RED = "red ball"


@pytest.fixture(scope="module")
def edits(semantic_run, tmp_path_factory) -> SimpleNamespace:
    """A copy of the semantic run, edited twice by the command: without "red ball" (with before | after renders)
    and keeping only "table"; the source and both edited runs open."""
    from runs import console, copy_run

    from ilov3splat_ns.editing.cli import EditConfig, run_edit
    from ilov3splat_ns.trained_run import TrainedRun

    root = tmp_path_factory.mktemp("edit")
    source = copy_run(semantic_run, root / "source")
    removed, kept = root / "no_red_ball", root / "table_only"
    codes = [console(run_edit, EditConfig, "--load-config", source, "--remove", RED, "--output-dir", removed,
                     "--render-views", "eval"),
             console(run_edit, EditConfig, "--load-config", source, "--keep", "table", "--output-dir", kept)]  # fmt: skip
    assert codes == [0, 0]
    record = json.loads((removed / "edit.json").read_text())
    return SimpleNamespace(source=source, run=TrainedRun.load(source), removed=removed, kept=kept, record=record,
                           removed_run=TrainedRun.load(Path(record["run"]["config"])),
                           kept_run=TrainedRun.load(Path(json.loads((kept / "edit.json").read_text())["run"]["config"])))  # fmt: skip


def _ground_truth(run):
    """Per eval view: (stem, camera, GT image [H, W, 4] in [0, 1], GT instance map [H, W]); the red-ball ids."""
    from PIL import Image

    from ilov3splat_ns.formats.ground_truth import load_ground_truth

    truth = load_ground_truth(run.scene_dir, require_points=False)
    views = []
    for stem, camera in run.eval_views():
        image = np.asarray(Image.open(run.scene_dir / "images" / f"{stem}.png").convert("RGBA")) / 255.0
        views.append((stem, camera, image, truth.instance_map(stem).astype(np.int64)))
    return views, truth


def _composite(image: np.ndarray, background: torch.Tensor) -> np.ndarray:
    """The GT image over the render's background, as nerfstudio's metrics compare them."""
    return image[..., :3] * image[..., 3:] + background.cpu().numpy() * (1 - image[..., 3:])


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10 * np.log10(np.mean((a - b) ** 2)))


@pytest.mark.slow
def test_removing_red_ball_clears_its_pixels_and_keeps_the_rest(edits) -> None:
    from scipy.ndimage import binary_dilation

    from ilov3splat_ns.query.scene_query import answer_queries

    run, edited = edits.run, edits.removed_run
    views, truth = _ground_truth(run)
    balls = truth.instances_of_category(RED)
    assert len(balls) == 2
    assert edited.num_gaussians == edits.record["num_gaussians"] < run.num_gaussians
    rows = []
    for stem, camera, image, instance_map in views:
        ball = np.isin(instance_map, balls)
        before, after = run.render_rgb(camera), edited.render_rgb(camera)
        gt = _composite(image, before["background"])
        b, a = before["rgb"].cpu().numpy(), after["rgb"].cpu().numpy()
        away = ~binary_dilation(ball, iterations=3)
        # Colour distance to the ground-truth image on the balls' pixels (the balls' own shaded colour there) ...
        before_dist, after_dist = (np.linalg.norm(x[ball] - gt[ball], axis=-1) for x in (b, a))
        rows.append({"view": stem, "ball_px": int(ball.sum()), "dist_before": float(before_dist.mean()),
                     "dist_after": float(after_dist.mean()), "ball_coloured_after": float((after_dist < 0.2).mean()),
                     "redness_before": float((b[ball, 0] - b[ball, 1:].max(-1)).mean()),
                     "redness_after": float((a[ball, 0] - a[ball, 1:].max(-1)).mean()),
                     # ... and PSNR against it away from them
                     "psnr_away_before": _psnr(b[away], gt[away]), "psnr_away_after": _psnr(a[away], gt[away])})  # fmt: skip
    print(json.dumps(rows, indent=1))
    for row in rows:
        assert row["ball_px"] > 50
        assert row["dist_before"] < 0.1 and row["redness_before"] > 0.25  # the unedited render shows the balls ...
        assert row["dist_after"] > 0.3 and row["redness_after"] < 0.1  # ... the edited one does not
        assert row["ball_coloured_after"] < 0.2  # (a few shaded ball pixels are as dark as the hole left there)
        assert row["psnr_away_after"] >= row["psnr_away_before"] - 0.5  # away from the balls: as before
    removed_ids = [inst["id"] for query in edits.record["remove"] for inst in query["instances"]]
    removed = torch.isin(run.clustering().labels.cpu(), torch.tensor(removed_ids))
    assert int(removed.sum()) == edits.record["num_removed"]
    assert edited.num_gaussians == run.num_gaussians - edits.record["num_removed"] - edits.record["num_floaters"]
    # Queries on the edited run: no red ball; the other objects still found.
    answers = answer_queries(edited, [RED, "blue box", "table"])
    assert answers[0].selection.is_empty
    assert not answers[1].selection.is_empty and not answers[2].selection.is_empty
    # Its clustering is the saved, restricted one (loaded, not recomputed), consistent with its Gaussians.
    from ilov3splat_ns.clustering.saved import load_clustering
    from ilov3splat_ns.trained_run import clustering_key

    saved = load_clustering(edited.clustering_path(), clustering_key(edited.checkpoint, ClusteringConfig())[1],
                            edited.num_gaussians)  # fmt: skip
    instances = edited.clustering()
    assert torch.equal(instances.labels, saved.labels) and instances.labels.shape == (edited.num_gaussians,)
    assert instances.num_instances == run.clustering().num_instances - len(removed_ids)
    # The before | after picture the command wrote.
    assert [Path(p).name for p in edits.record["renders"]] == [f"{stem}.png" for stem, *_ in views]


@pytest.mark.slow
def test_edited_run_is_the_source_subset_and_renders_as_its_masked_render(edits) -> None:
    run, edited = edits.run, edits.removed_run
    labels = run.clustering().labels.cpu()
    removed_ids = [inst["id"] for q in edits.record["remove"] for inst in q["instances"]]
    keep = ~torch.isin(labels, torch.tensor(removed_ids))
    from ilov3splat_ns.editing.scene_edit import floaters_in_boxes

    keep &= ~floaters_in_boxes(run.means, labels, run.clustering(), removed_ids)
    assert int(keep.sum()) == edited.num_gaussians
    assert torch.equal(edited.means.cpu(), run.means.cpu()[keep])
    assert torch.equal(edited.instance_features.cpu(), run.instance_features.cpu()[keep])
    assert torch.equal(edited.language_codes().cpu(), run.language_codes().cpu()[keep])  # the field stays
    for _, camera in run.eval_views():
        assert torch.allclose(edited.render_rgb(camera)["rgb"], run.render_rgb(camera, keep)["rgb"], atol=1e-6)
    # Adam's moments follow the Gaussians (a resumed ns-train sees matching shapes).
    state = torch.load(edited.checkpoint, map_location="cpu", weights_only=False)
    for name in ("means", "instance_features"):
        moments = next(iter(state["optimizers"][name]["state"].values()))
        assert moments["exp_avg"].shape[0] == edited.num_gaussians


@pytest.mark.slow
def test_keep_table_renders_only_the_table(edits) -> None:
    run, kept = edits.run, edits.kept_run
    record = json.loads((edits.kept / "edit.json").read_text())
    (table,) = record["keep"][0]["instances"]
    labels = run.clustering().labels.cpu()
    only = labels == table["id"]
    assert kept.num_gaussians == int(only.sum()) == table["num_gaussians"]
    assert torch.equal(kept.means.cpu(), run.means.cpu()[only])
    views, truth = _ground_truth(run)
    objects = [i for i in truth.instance_ids]
    for stem, camera, image, instance_map in views:
        rendered = kept.render_rgb(camera)["rgb"]
        assert torch.allclose(rendered, run.render_rgb(camera, only)["rgb"], atol=1e-6)
        gt = _composite(image, run.render_rgb(camera)["background"])
        on_objects = np.isin(instance_map, objects)
        colours = {i: gt[instance_map == i].mean(0) for i in objects if (instance_map == i).sum() > 20}
        image_np = rendered.cpu().numpy()
        for instance, colour in colours.items():  # no object's colour left where it was
            assert np.linalg.norm(image_np[instance_map == instance] - colour, axis=-1).mean() > 0.2, (stem, instance)
        assert on_objects.any()


@pytest.mark.slow
def test_edited_ply_equals_ns_export_of_the_remaining_gaussians(edits, tmp_path) -> None:
    from nerfstudio.scripts.exporter import ExportGaussianSplat
    from plyfile import PlyData

    from ilov3splat_ns.query.export import ns_export_rows

    ours = PlyData.read(str(edits.removed / "splat.ply"))["vertex"]
    ExportGaussianSplat(load_config=edits.source, output_dir=tmp_path / "source").main()
    ExportGaussianSplat(load_config=Path(edits.record["run"]["config"]), output_dir=tmp_path / "edited").main()
    source = PlyData.read(str(tmp_path / "source" / "splat.ply"))["vertex"]
    edited = PlyData.read(str(tmp_path / "edited" / "splat.ply"))["vertex"]
    names = [p.name for p in ours.properties]
    assert names == [p.name for p in source.properties] == [p.name for p in edited.properties]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] and len(names) == 62
    assert all(p.val_dtype in ("f4", "float32", "float") for p in ours.properties)
    # Rows: ns-export writes the visible, finite Gaussians of a run, in order; ours are the remaining ones of those.
    run = edits.run
    visible = ns_export_rows(run.splat_parameters())
    keep = edited_keep(run, edits.removed_run).numpy()
    rows = (keep & visible)[visible]
    assert len(ours.data) == int((keep & visible).sum()) == edits.record["ply"]["num_gaussians"]
    for name in names:
        assert np.array_equal(ours[name], source[name][rows]), name
        assert np.array_equal(ours[name], edited[name]), name


@pytest.mark.slow
def test_edited_run_opens_in_eval_setup_and_ns_eval(edits, tmp_path) -> None:
    from nerfstudio.utils.eval_utils import eval_setup
    from runs import ns_eval

    from ilov3splat_ns.trained_run import check_run_for_nerfstudio

    config = Path(edits.record["run"]["config"])
    check_run_for_nerfstudio(["--load-config", str(config)])  # what ns-viewer / ns-eval check first: no error
    _, pipeline, checkpoint, step = eval_setup(config, test_mode="test")  # what ns-viewer / ns-eval / ns-render do
    assert Path(checkpoint).parent == config.parent / "nerfstudio_models"
    assert pipeline.model.num_points == edits.removed_run.num_gaussians
    results = ns_eval(config, tmp_path / "eval.json")
    print({k: round(results[k], 3) for k in ("psnr", "ssim", "selection_miou") if k in results})
    assert 15 < results["psnr"] < 60  # the eval images still show the balls the edited scene no longer has
    record = json.loads((config.parent / "edit.json").read_text())
    assert record["source"]["config"] == str(edits.source) and record["remove"][0]["query"] == RED
    assert record["selection"] == {"threshold": 0.85, "threshold_mode": "relative", "min_score": 0.55,
                                   "score_level": "instance"}  # fmt: skip


@pytest.mark.slow
def test_panel_hides_and_isolates_the_selection_and_saves_the_edit(edits) -> None:
    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(edits.source)
    model, panel = run.pipeline.model, run.pipeline.Ilov3Splat
    panel.attach(run)
    _, camera = run.eval_views()[0]
    plain = model.get_outputs_for_camera(camera)["rgb"]
    panel._elements["query"].value = RED
    (result,) = panel.update_query()
    selected = result.selection.mask.cpu()
    assert torch.equal(model.get_outputs_for_camera(camera)["rgb"], plain)  # a query alone: the RGB unchanged
    panel._toggled("hide", True)  # the "Hide selection" checkbox
    hidden = model.get_outputs_for_camera(camera)
    assert torch.allclose(hidden["rgb"], run.render_rgb(camera, ~selected)["rgb"], atol=1e-6)
    changed = (hidden["rgb"] - plain).abs().amax(-1) > 0.1
    assert 0.005 < float(changed.float().mean()) < 0.5 and "selection" in hidden
    panel._toggled("only", True)  # "Show only selection": unticks Hide
    assert panel._get("hide_selection") is False and panel._get("show_only_selection") is True
    only = model.get_outputs_for_camera(camera)["rgb"]
    assert torch.allclose(only, run.render_rgb(camera, selected)["rgb"], atol=1e-6)
    panel._toggled("only", False)
    assert torch.equal(model.get_outputs_for_camera(camera)["rgb"], plain)

    panel._toggled("hide", True)
    folder = panel.save_edited_scene()
    assert folder is not None and folder.parent == edits.source.parent / "edits"
    saved = json.loads((folder / "edit.json").read_text())
    assert saved["viewer"]["queries"] == [RED] and saved["viewer"]["mode"] == "remove"
    edited = TrainedRun.load(Path(saved["run"]["config"]))
    assert edited.num_gaussians == saved["num_gaussians"] <= int((~selected).sum())
    keep = edited_keep(run, edited)
    assert not bool((keep & selected).any())
    assert torch.allclose(edited.render_rgb(camera)["rgb"], run.render_rgb(camera, keep)["rgb"], atol=1e-6)
    assert panel.save_edited_scene() != folder  # a second save: a new folder, the first untouched
    panel.clear()
    panel._toggled("hide", False)


def edited_keep(run, edited) -> torch.Tensor:
    """bool [N]: the Gaussians of `run` that `edited` kept (matched by their means, which an edit copies)."""
    index = {tuple(m): i for i, m in enumerate(run.means.cpu().numpy())}
    keep = torch.zeros(run.num_gaussians, dtype=torch.bool)
    keep[[index[tuple(m)] for m in edited.means.cpu().numpy()]] = True
    return keep


@pytest.mark.slow
@pytest.mark.parametrize("case", ["unknown", "everything", "exists", "nothing"])
def test_bad_edits_are_one_line_and_write_nothing(edits, tmp_path, capsys, case) -> None:
    from runs import console

    from ilov3splat_ns.editing.cli import EditConfig, run_edit

    out = tmp_path / "out"
    args = {"unknown": ["--remove", "purple elephant"], "everything": ["--keep", RED, "--remove", RED],
            "exists": ["--remove", RED], "nothing": []}[case]  # fmt: skip
    if case == "exists":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    code = console(run_edit, EditConfig, "--load-config", edits.source, "--output-dir", out, *args)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: "), err
    expected = {"unknown": "no match", "everything": "removes every Gaussian", "exists": "exists; choose a new",
                "nothing": "nothing to edit"}[case]  # fmt: skip
    assert expected in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == (["out"] if case == "exists" else [])  # no partial folder
    if case == "exists":
        assert [p.name for p in out.iterdir()] == ["notes.txt"] and (out / "notes.txt").read_text() == "mine"
