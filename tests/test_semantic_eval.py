"""`ns-eval` on small trained synthetic runs in the LERF-OVS and ScanNet layouts reports the semantic metrics, equal
to the standalone evaluators'. The runs are the session's (conftest: `tiny_run` in the LERF-OVS layout, 40 steps;
`tiny_scannet_run`, 30 steps); ns-eval runs in-process."""

from __future__ import annotations

from pathlib import Path
from typing import Tuple

import numpy as np
import pytest
import runs

pytestmark = pytest.mark.slow


def _ns_eval(config: Path, out: Path, capsys) -> Tuple[dict, str]:
    results = runs.ns_eval(config, out / "eval.json", out / "renders")
    return results, capsys.readouterr().out


def test_ns_eval_in_lerf_layout(tiny_run, small_scene: Path, tmp_path: Path, capsys) -> None:
    from ilov3splat_ns.clustering.two_stage import ClusteringConfig
    from ilov3splat_ns.evaluation.cli import EvalSelectionConfig, eval_selection
    from ilov3splat_ns.evaluation.labels import instance_map_selection_labels
    from ilov3splat_ns.evaluation.protocols import SemanticEvalConfig, evaluate_selection
    from ilov3splat_ns.trained_run import TrainedRun

    # the session's tiny run, trained on small_scene in the LERF-OVS layout with every frame labelled
    config, stems = tiny_run.config, tiny_run.stems
    assert len(stems) == 12  # train and eval views alike
    results, stdout = _ns_eval(config, tmp_path, capsys)
    assert results["psnr"] > 10.0  # nerfstudio's metrics are still there
    assert "3D object selection (lerf-ovs" in stdout
    clustering = ClusteringConfig(min_cluster_size=10, min_instance_size=5)
    standalone = eval_selection(EvalSelectionConfig(load_config=config, clustering=clustering,
                                                    output_path=tmp_path / "eval_selection.json"))  # fmt: skip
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


def test_ns_eval_in_scannet_layout(tiny_scannet_run, tmp_path: Path, capsys) -> None:
    from ilov3splat_ns.clustering.two_stage import ClusteringConfig
    from ilov3splat_ns.evaluation.cli import EvalInstancesConfig, eval_instances

    config, expected = tiny_scannet_run.config, tiny_scannet_run.expected
    results, stdout = _ns_eval(config, tmp_path, capsys)
    assert "psnr" in results and "selection_miou" not in results  # no 2D labels in a ScanNet folder
    assert "class-agnostic instances (scannet" in stdout
    clustering = ClusteringConfig(min_cluster_size=10, min_instance_size=5)
    standalone = eval_instances(EvalInstancesConfig(load_config=config, clustering=clustering, write_renders=False,
                                                    output_path=tmp_path / "eval_instances.json"))  # fmt: skip
    assert standalone["source"] == "scannet" and standalone["excluded_classes"] == ["wall", "floor", "ceiling"]
    assert results["instance_count"] == standalone["count"] == len(np.unique(expected[expected > 0]))
    assert results["instance_miou"] == standalone["miou"] and results["instance_macc"] == standalone["macc"]
    print(f"ScanNet layout: instance mIoU {results['instance_miou']:.4f}, mAcc {results['instance_macc']:.4f} over "
          f"{results['instance_count']} GT instances ({standalone['num_predicted']} predicted)")  # fmt: skip
    assert 0.0 < results["instance_miou"] < 1.0
