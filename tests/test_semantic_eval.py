"""`ns-eval` on small trained synthetic runs in the LERF-OVS and ScanNet layouts reports the semantic metrics, equal
to the standalone evaluators'."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Tuple

import numpy as np
import pytest
from scene_layouts import export_lerf_layout, export_scannet_layout

pytestmark = pytest.mark.slow

ITERATIONS = 30


def _run(*command: str) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", *command], capture_output=True, text=True, check=False)
    assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def _train(output_dir: Path, *dataparser: str) -> Path:
    _run(
        "nerfstudio.scripts.train", "ilov3splat",
        "--output-dir", str(output_dir), "--experiment-name", "e", "--timestamp", "run",
        "--max-num-iterations", str(ITERATIONS), "--steps-per-save", str(ITERATIONS), "--vis", "tensorboard",
        "--pipeline.model.warmup-length", "5", "--pipeline.model.refine-every", "5",
        "--pipeline.model.semantic-start-step", "5",
        "--pipeline.model.language-field.grids.grids.0.log2-hashmap-size", "12",
        "--pipeline.model.language-field.grids.grids.1.log2-hashmap-size", "12",
        # A short run has few Gaussians: small clusters, so that there are instances to score.
        "--pipeline.semantic-eval.clustering.min-cluster-size", "10",
        "--pipeline.semantic-eval.clustering.min-instance-size", "5",
        *dataparser,
    )  # fmt: skip
    return output_dir / "e" / "ilov3splat" / "run" / "config.yml"


def _ns_eval(config: Path, out: Path) -> Tuple[dict, str]:
    result = _run("nerfstudio.scripts.eval", "--load-config", str(config), "--output-path", str(out / "eval.json"),
                  "--render-output-path", str(out / "renders"))  # fmt: skip
    return json.loads((out / "eval.json").read_text())["results"], result.stdout


def test_ns_eval_in_lerf_layout(small_scene: Path, tmp_path: Path) -> None:
    from ilov3splat_ns.clustering.two_stage import ClusteringConfig
    from ilov3splat_ns.evaluation.cli import EvalSelectionConfig, eval_selection
    from ilov3splat_ns.evaluation.labels import instance_map_selection_labels
    from ilov3splat_ns.evaluation.protocols import SemanticEvalConfig, evaluate_selection
    from ilov3splat_ns.trained_run import TrainedRun

    stems = [f"frame_{i:05d}" for i in range(12)]  # every frame: train and eval views alike
    scene, label_dir = export_lerf_layout(small_scene, tmp_path, "tabletop", stems)
    config = _train(tmp_path / "out", "nerfstudio-data", "--data", str(scene))
    results, stdout = _ns_eval(config, tmp_path)
    assert results["psnr"] > 10.0  # nerfstudio's metrics are still there
    assert "3D object selection (lerf-ovs" in stdout
    clustering = ClusteringConfig(min_cluster_size=10, min_instance_size=5)
    standalone = eval_selection(EvalSelectionConfig(load_config=config, clustering=clustering))
    assert standalone["source"] == "lerf-ovs" and standalone["count"] == results["selection_pairs"] > 12
    assert results["selection_miou"] == standalone["miou"] and results["selection_macc"] == standalone["macc"]
    for pair in standalone["pairs"]:
        assert results["selection_ious"][pair["view"]][pair["category"]] == pair["iou"]
    print(f"LERF layout: selection mIoU {results['selection_miou']:.4f}, mAcc {results['selection_macc']:.4f} over "
          f"{results['selection_pairs']} pairs, PSNR {results['psnr']:.2f}")  # fmt: skip
    assert 0.0 < results["selection_miou"] < 1.0
    pngs = sorted((tmp_path / "renders" / "selection").rglob("*.png"))
    assert len(pngs) == results["selection_pairs"] and (tmp_path / "renders" / "selection" / "frame_00000").is_dir()
    # The same run scored against the pixel instance maps of the same frames: the polygon labels reproduce it.
    run = TrainedRun.load(config)
    pixel_labels = instance_map_selection_labels(small_scene, stems)
    pixel_labels.split = "all"
    pixel = evaluate_selection(run, pixel_labels, SemanticEvalConfig(clustering=clustering))
    by_pair = {(p["view"], p["category"]): p["iou"] for p in pixel["pairs"]}
    assert set(by_pair) == {(p["view"], p["category"]) for p in standalone["pairs"]}
    assert max(abs(by_pair[(p["view"], p["category"])] - p["iou"]) for p in standalone["pairs"]) < 0.02
    assert abs(pixel["miou"] - standalone["miou"]) < 0.02


def test_ns_eval_in_scannet_layout(small_scene: Path, tmp_path: Path) -> None:
    from ilov3splat_ns.clustering.two_stage import ClusteringConfig
    from ilov3splat_ns.evaluation.cli import EvalInstancesConfig, eval_instances

    scene, expected = export_scannet_layout(small_scene, tmp_path)
    config = _train(tmp_path / "out", "scannet-data", "--data", str(scene), "--ply-file-path",
                    str(scene / "scene0000_00_vh_clean_2.ply"))  # fmt: skip
    results, stdout = _ns_eval(config, tmp_path)
    assert "psnr" in results and "selection_miou" not in results  # no 2D labels in a ScanNet folder
    assert "class-agnostic instances (scannet" in stdout
    clustering = ClusteringConfig(min_cluster_size=10, min_instance_size=5)
    standalone = eval_instances(EvalInstancesConfig(load_config=config, clustering=clustering, write_renders=False))
    assert standalone["source"] == "scannet" and standalone["excluded_classes"] == ["wall", "floor", "ceiling"]
    assert results["instance_count"] == standalone["count"] == len(np.unique(expected[expected > 0]))
    assert results["instance_miou"] == standalone["miou"] and results["instance_macc"] == standalone["macc"]
    print(f"ScanNet layout: instance mIoU {results['instance_miou']:.4f}, mAcc {results['instance_macc']:.4f} over "
          f"{results['instance_count']} GT instances ({standalone['num_predicted']} predicted)")  # fmt: skip
    assert 0.0 < results["instance_miou"] < 1.0
