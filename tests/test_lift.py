"""`ilov3splat-lift`: blending-weight votes in closed form (two Gaussians, one view, against the reference
rasteriser), lifted codes and their decoding, the mask association; lifted runs of an RGB-only run, of a
splatfacto-format checkpoint and of a 3DGS PLY on the demo scene answering the demo queries through the unchanged
consumers; bad input in one line, exit 2."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ilov3splat_ns.fields.lifted_language import LiftedLanguage
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.kernels.backend import blending_weight_sums
from ilov3splat_ns.lift.accumulate import LiftAccumulator, mask_indicators, scene_basis
from ilov3splat_ns.lift.instances import associate_masks, instance_features

# ----------------------------------------------------------------------------------------------------------------
# Closed form

SIZE, FOCAL = 16, 16.0


def _two_gaussians():
    """Two isotropic Gaussians in front of an identity camera (16 x 16 pixels, one tile), the nearer one left."""
    means = torch.tensor([[-0.2, 0.05, 2.0], [0.25, -0.1, 3.0]])
    sigma = torch.tensor([0.15, 0.2])
    opacities = torch.tensor([0.7, 0.8])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2)
    scales = sigma[:, None].expand(2, 3).contiguous()
    viewmat = torch.eye(4)[None]
    K = torch.tensor([[[FOCAL, 0.0, SIZE / 2], [0.0, FOCAL, SIZE / 2], [0.0, 0.0, 1.0]]])
    return means, quats, scales, opacities, viewmat, K


def _expected_weights(means, scales, opacities) -> torch.Tensor:
    """[2, H, W] blending weights w_i(p) = T_i(p) alpha_i(p) written out: projected mean (f x / z + c), 2D covariance
    J s^2 J^T + 0.3 I (gsplat's classic eps2d), alpha = o exp(-d^T conic d / 2) (skipped below 1/255), front to back."""
    rows, cols = torch.meshgrid(torch.arange(SIZE, dtype=torch.float64), torch.arange(SIZE, dtype=torch.float64),
                                indexing="ij")  # fmt: skip
    pixels = torch.stack([cols + 0.5, rows + 0.5], dim=-1)  # (x, y) pixel centres
    alphas = []
    for (x, y, z), s, o in zip(means.double(), scales[:, 0].double(), opacities.double()):
        centre = torch.stack([FOCAL * x / z + SIZE / 2, FOCAL * y / z + SIZE / 2])
        J = torch.tensor(
            [[FOCAL / z, 0.0, -FOCAL * x / z**2], [0.0, FOCAL / z, -FOCAL * y / z**2]], dtype=torch.float64
        )
        cov = s**2 * J @ J.T + 0.3 * torch.eye(2, dtype=torch.float64)
        d = pixels - centre
        alpha = o * torch.exp(-0.5 * torch.einsum("hwi,ij,hwj->hw", d, torch.linalg.inv(cov), d))
        alphas.append(torch.where(alpha >= 1 / 255, alpha, 0.0))
    order = torch.argsort(means[:, 2])
    weights = torch.zeros(2, SIZE, SIZE, dtype=torch.float64)
    transmittance = torch.ones(SIZE, SIZE, dtype=torch.float64)
    for i in order.tolist():
        weights[i] = transmittance * alphas[i]
        transmittance = transmittance * (1 - alphas[i])
    return weights


def _masks() -> np.ndarray:
    """[16, 16] mask ids: 0 on the left half, 1 on the right, -1 (no mask) on the 7 top rows."""
    masks = np.zeros((SIZE, SIZE), np.int16)
    masks[:, SIZE // 2 :] = 1
    masks[:7] = -1
    return masks


def test_votes_are_each_gaussians_blending_weight_per_mask() -> None:
    means, quats, scales, opacities, viewmat, K = _two_gaussians()
    masks = _masks()
    indicators = mask_indicators(torch.from_numpy(masks).long(), 2)
    sums, meta = blending_weight_sums(means, quats, scales, opacities, viewmat, K, SIZE, SIZE, indicators,
                                      backend="reference")  # fmt: skip
    weights = _expected_weights(means, scales, opacities)
    inside = [torch.from_numpy(masks == m) for m in (0, 1)]
    expected = torch.stack([*(weights[:, mask].sum(-1) for mask in inside), weights.sum((1, 2))], dim=1)
    assert sums.shape == (2, 3)
    assert torch.allclose(sums.double(), expected, rtol=1e-4, atol=1e-5), (sums, expected)
    assert expected[0, 0] > 3 * expected[0, 1] and expected[1, 1] > 3 * expected[1, 0]  # left / right, as placed
    assert float(expected[:, :2].sum()) < float(expected[:, 2].sum()) - 0.5  # the top rows are in no mask
    assert (meta["radii"][0] > 0).all()


def _view(masks: np.ndarray, clip: np.ndarray, pyramid=None, scales=None) -> ViewCache:
    return ViewCache(stem="v", height=masks.shape[0], width=masks.shape[1], masks=masks, clip=clip, pyramid=pyramid,
                     pyramid_scales=scales)  # fmt: skip


def test_lifted_codes_decode_to_the_weighted_mean_of_the_hybrid_targets() -> None:
    means, quats, scales, opacities, viewmat, K = _two_gaussians()
    masks = _masks()
    clip = np.eye(4, dtype=np.float32)[:2]  # mask 0 -> e0, mask 1 -> e1
    tile = np.zeros((1, 2, 2, 4), np.float32)
    tile[..., 2] = 1.0  # one scale, every tile e2
    view = _view(masks, clip, tile, (0.2,))
    indicators = mask_indicators(torch.from_numpy(masks).long(), 2)
    sums, meta = blending_weight_sums(means, quats, scales, opacities, viewmat, K, SIZE, SIZE, indicators,
                                      backend="reference")  # fmt: skip
    basis = scene_basis([view], rank=8)
    assert basis.shape == (3, 4)  # e0, e1, e2 span the cache's embeddings
    accumulator = LiftAccumulator(2, basis, (0.2,))
    accumulator.add_view("v", sums, meta["means2d"][0], meta["radii"][0], view, SIZE, SIZE)
    w = 0.5
    decoder = LiftedLanguage(basis.shape[0], 4, (0.2,))
    decoder.basis.copy_(basis)
    decoded = decoder(accumulator.codes(w), 0.3)
    votes, total = sums[:, :2].double(), sums[:, 2].double()
    fraction = votes.sum(1) / total
    expected = torch.nn.functional.normalize(torch.cat([w * votes / total[:, None], (1 - w * fraction)[:, None],
                                                        torch.zeros(2, 1, dtype=torch.float64)], dim=1), dim=-1)  # fmt: skip
    assert torch.allclose(decoded.double(), expected, atol=1e-5), (decoded, expected)
    # mask only (no pyramid): the vote-weighted mean of the masks' embeddings
    plain = LiftAccumulator(2, basis, ())
    plain.add_view("v", sums, meta["means2d"][0], meta["radii"][0], _view(masks, clip), SIZE, SIZE)
    only_masks = LiftedLanguage(basis.shape[0], 4, ())
    only_masks.basis.copy_(basis)
    mean = torch.nn.functional.normalize(votes @ torch.from_numpy(clip).double(), dim=-1)
    assert torch.allclose(only_masks(plain.codes(w), 0.1).double(), mean, atol=1e-5)
    # resuming from the saved state gives the same codes
    again = LiftAccumulator.from_state(accumulator.state())
    assert torch.equal(again.codes(w), accumulator.codes(w)) and again.done == ["v"]


def test_masks_sharing_gaussians_across_views_are_one_instance() -> None:
    # 7 Gaussians, 3 views. View 0: mask 0 = {0, 1, 2}, mask 1 = {3, 4, 5}. View 1 (does not see 5): mask 2 =
    # {0, 1, 2}, mask 3 = {3, 4}. View 2: mask 4 = {2, 3, 6}, overlapping masks 0 and 1 by one Gaussian each.
    def view(pairs):
        return np.array([[g, m, 1.0] for g, m in pairs], np.float64)

    assignments = [view([(0, 0), (1, 0), (2, 0), (3, 1), (4, 1), (5, 1)]),
                   view([(0, 2), (1, 2), (2, 2), (3, 3), (4, 3)]),
                   view([(2, 4), (3, 4), (6, 4)])]  # fmt: skip
    visible = [np.arange(6), np.arange(5), np.arange(7)]
    labels, count = associate_masks(assignments, visible, [0, 0, 1, 1, 2], 7, min_iou=0.5)
    assert count == 3
    assert labels[0] == labels[2] and labels[1] == labels[3]
    assert len({labels[0], labels[1], labels[4]}) == 3
    # mask 1 vs 3: {3, 4} shared; mask 1 has 2 Gaussians view 1 sees, mask 3 has 2: IoU 1 (Gaussian 5 is hidden)
    features = instance_features(assignments, labels, count, torch.ones(7), dim=16)
    assert torch.equal(features[0], features[1]) and torch.equal(features[3], features[5])
    assert not torch.equal(features[0], features[3])
    assert math.isclose(float(features[0].norm()), 1.0, rel_tol=1e-5)
    # Gaussian 2: two votes for instance 0, one for instance 2; Gaussian 6 only for instance 2
    assert torch.equal(features[2], features[0]) and not torch.equal(features[6], features[0])


# ----------------------------------------------------------------------------------------------------------------
# Lifted runs on the demo scene (RGB-only run, tests/runs.py LIFT_RGB)


def _lift(*args) -> tuple:
    from runs import console

    from ilov3splat_ns.lift.cli import LiftConfig, main

    return console(main, LiftConfig, *args)


@pytest.fixture(scope="module")
def lifted_runs(lift_rgb_run: Path, tmp_path_factory) -> dict:
    """The RGB-only run lifted, and its Gaussians as a splatfacto-format run, lifted."""
    from lift_sources import write_splatfacto_run

    root = tmp_path_factory.mktemp("lifted")
    assert _lift("--load-config", lift_rgb_run, "--output-dir", root / "a", "--timestamp", "rgb") == 0
    splatfacto = write_splatfacto_run(lift_rgb_run, root / "splatfacto")
    assert _lift("--load-config", splatfacto, "--output-dir", root / "b", "--timestamp", "sf") == 0
    return {"rgb": next((root / "a").glob("*/ilov3splat/rgb/config.yml")),
            "splatfacto": root / "b" / "sf" / "ilov3splat" / "sf" / "config.yml", "source": lift_rgb_run}  # fmt: skip


def _gt_centroids(scene: Path) -> dict:
    points = np.load(scene / "gt_points.npz")
    return {int(i): points["points"][points["instance"] == i].mean(0) for i in np.unique(points["instance"]) if i > 0}


def _check_demo_queries(config: Path) -> None:
    from ilov3splat_ns.query.scene_query import answer_queries
    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(config)
    red, table, banana = answer_queries(run, ["red ball", "table", "a banana"])
    positions = run.gaussians_in_scene_frame()
    centroids = _gt_centroids(run.scene_dir)
    found = sorted(positions[inst.gaussian_indices.numpy()].mean(0).tolist() for inst in red.selection.instances)
    tables = [positions[i.gaussian_indices.numpy()] for i in table.selection.instances]
    distances = [min(np.linalg.norm(np.array(f) - centroids[g]) for f in found) for g in (1, 4)] if found else []
    print(f"{config.parent.name}: {len(found)} red balls, {np.round(distances, 4).tolist()} m from GT 1 and 4; "
          f"{len(tables)} table instance(s), median z {[round(float(np.median(t[:, 2])), 4) for t in tables]}, "
          f"x/y extent {[np.round(np.ptp(t[:, :2], axis=0), 3).tolist() for t in tables]}")  # fmt: skip
    assert len(found) == 2, red.summary()
    # the two red balls (GT instances 1 and 4), one each, within 5 cm of their GT centroids
    for gt in (centroids[1], centroids[4]):
        assert min(np.linalg.norm(np.array(f) - gt) for f in found) < 0.05, (found, centroids)
    assert len(table.selection.instances) == 1
    table_points = tables[0]
    assert abs(float(np.median(table_points[:, 2]))) < 0.03  # the table top is the plane z = 0
    assert np.ptp(table_points[:, 0]) > 1.0 and np.ptp(table_points[:, 1]) > 1.0  # 1.5 m square
    assert banana.selection.is_empty


@pytest.mark.parametrize("kind", ["rgb", "splatfacto"])
def test_lifted_run_answers_the_demo_queries(lifted_runs: dict, kind: str) -> None:
    _check_demo_queries(lifted_runs[kind])
    record = json.loads((lifted_runs[kind].parent / "lift.json").read_text())
    assert record["source"]["method"] == {"rgb": "ilov3splat-short", "splatfacto": "splatfacto"}[kind]
    assert record["views"] == 18 and record["gaussians_seen"] > 0.9 * record["gaussians"]


def test_lifted_run_scores_and_records_how_it_was_made(lifted_runs: dict, tmp_path: Path) -> None:
    import runs

    from ilov3splat_ns.evaluation.cli import EvalInstancesConfig, EvalSelectionConfig, eval_instances, eval_selection

    config = lifted_runs["rgb"]
    instances = eval_instances(EvalInstancesConfig(load_config=config, output_path=tmp_path / "i.json"))
    selection = eval_selection(EvalSelectionConfig(load_config=config, output_path=tmp_path / "s.json"))
    print(f"lifted run: instance mIoU {instances['miou']:.4f} ({instances['num_gt']} GT), selection mIoU "
          f"{selection['miou']:.4f}")  # fmt: skip
    assert instances["miou"] > 0.9 and instances["num_gt"] == 5, instances
    assert selection["miou"] > 0.85, selection
    # ns-eval renders the lifted run as the source (same Gaussians): the same PSNR
    lifted = runs.ns_eval(config, tmp_path / "eval.json")
    source = runs.ns_eval(lifted_runs["source"], tmp_path / "source.json")
    assert abs(lifted["psnr"] - source["psnr"]) < 1e-3, (lifted["psnr"], source["psnr"])
    checkpoint = torch.load(next((config.parent / "nerfstudio_models").glob("step-*.ckpt")), weights_only=False)
    extra = checkpoint["pipeline"]["_model._extra_state"]
    assert extra["lifted"]["command"] == "ilov3splat-lift" and extra["semantics"]["producer"] == "oracle"


def test_viewer_panel_queries_a_lifted_run(lifted_runs: dict) -> None:
    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(lifted_runs["rgb"])
    model, panel = run.pipeline.model, run.pipeline.Ilov3Splat
    panel.attach(run)
    _, camera = run.eval_views()[0]
    panel._elements["query"].value = "red ball, a banana"
    results = panel.update_query()
    out = model.get_outputs_for_camera(camera)
    assert {"relevancy", "selection", "instances"} <= set(out)
    assert len(results[0].selection.instances) == 2 and results[1].selection.is_empty
    panel.clear()


def test_a_3dgs_ply_with_its_dataset_is_lifted(lifted_runs: dict, tmp_path: Path) -> None:
    from lift_sources import run_gaussians, write_3dgs_ply

    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(lifted_runs["rgb"])  # the source run's dataparser frame (the same dataparser)
    transform, scale = run.dataparser_transform()
    gaussians, _ = run_gaussians(lifted_runs["source"])
    ply = write_3dgs_ply(gaussians, transform, scale, tmp_path / "point_cloud.ply")
    assert _lift("--ply", ply, "--data", run.scene_dir, "--output-dir", tmp_path / "out") == 0
    _check_demo_queries(next((tmp_path / "out").glob("*/ilov3splat/lifted/config.yml")))


def test_an_interrupted_lift_resumes_from_the_views_summed(lifted_runs: dict, tmp_path: Path, monkeypatch,
                                                           capsys) -> None:  # fmt: skip
    from ilov3splat_ns.lift import cli

    add_view, calls = cli.LiftAccumulator.add_view, []

    def interrupted(self, *args, **kwargs):
        if len(calls) == 7:
            raise KeyboardInterrupt
        calls.append(args[0])
        return add_view(self, *args, **kwargs)

    out = tmp_path / "out"
    args = ("--load-config", lifted_runs["source"], "--output-dir", out, "--timestamp", "rgb", "--save-every-s", "0")
    monkeypatch.setattr(cli.LiftAccumulator, "add_view", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _lift(*args)
    run_dir = next(out.glob("*/ilov3splat/rgb"))
    assert (run_dir / cli.STATE_FILE).is_file() and not (run_dir / "config.yml").exists()
    monkeypatch.setattr(cli.LiftAccumulator, "add_view", add_view)
    capsys.readouterr()
    assert _lift(*args) == 0
    assert "resuming: 7 of 18 views already summed" in capsys.readouterr().out
    assert not (run_dir / cli.STATE_FILE).exists()

    def codes(config: Path) -> dict:
        state = torch.load(next((config.parent / "nerfstudio_models").glob("step-*.ckpt")), weights_only=False)
        return {k: state["pipeline"][f"_model.gauss_params.{k}"] for k in ("lifted_language", "instance_features")}

    resumed, whole = codes(run_dir / "config.yml"), codes(lifted_runs["rgb"])
    assert torch.allclose(resumed["lifted_language"], whole["lifted_language"], atol=1e-6)
    assert torch.equal(resumed["instance_features"], whole["instance_features"])
    assert _lift(*args) == 0 and "already lifted" in capsys.readouterr().out  # a finished lift is not redone


# ----------------------------------------------------------------------------------------------------------------
# Bad input: one line, exit 2, nothing written


def _one_line_error(capsys, code: int) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2, err[-2000:]
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err[-2000:]
    return lines[0]


def test_a_run_without_cameras_is_refused(lift_rgb_run: Path, tmp_path: Path, capsys) -> None:
    import yaml
    from runs import copy_run

    config = copy_run(lift_rgb_run, tmp_path / "copy")
    saved = yaml.load(config.read_text(), Loader=yaml.Loader)
    empty = tmp_path / "no_cameras"
    empty.mkdir()
    saved.pipeline.datamanager.data = saved.pipeline.datamanager.dataparser.data = empty
    config.write_text(yaml.dump(saved))
    line = _one_line_error(capsys, _lift("--load-config", config, "--output-dir", tmp_path / "out"))
    assert "no cameras" in line and str(empty) in line
    assert not (tmp_path / "out").exists()


def test_a_ply_without_opacities_is_refused(lift_rgb_run: Path, tmp_path: Path, capsys) -> None:
    from lift_sources import run_gaussians, write_3dgs_ply

    gaussians, _ = run_gaussians(lift_rgb_run)
    ply = write_3dgs_ply(gaussians, np.eye(3, 4), 1.0, tmp_path / "points.ply", drop=("opacity",))
    data = _scene_of(lift_rgb_run)
    line = _one_line_error(capsys, _lift("--ply", ply, "--data", data, "--output-dir", tmp_path / "out"))
    assert "opacity" in line and str(ply) in line
    assert not (tmp_path / "out").exists()


def _scene_of(config: Path) -> Path:
    import yaml

    saved = yaml.load(Path(config).read_text(), Loader=yaml.Loader)
    return Path(saved.pipeline.datamanager.dataparser.data)


def test_a_cache_of_another_scene_is_refused(lift_rgb_run: Path, small_scene: Path, tmp_path: Path, capsys) -> None:
    from lift_sources import run_gaussians, write_3dgs_ply

    scene = tmp_path / "scene"
    shutil.copytree(_scene_of(lift_rgb_run), scene, ignore=shutil.ignore_patterns("ilov3splat_cache"))
    shutil.copytree(small_scene / "ilov3splat_cache", scene / "ilov3splat_cache")  # another scene's cache
    gaussians, _ = run_gaussians(lift_rgb_run)
    ply = write_3dgs_ply(gaussians, np.eye(3, 4), 1.0, tmp_path / "point_cloud.ply")
    line = _one_line_error(capsys, _lift("--ply", ply, "--data", scene, "--output-dir", tmp_path / "out"))
    assert "ilov3splat_cache" in line and ("other images" in line or "not in the semantic cache" in line), line
    assert not (tmp_path / "out").exists()
