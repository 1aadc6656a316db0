"""Counts in clutter: train the cluttered open-backdrop scenes once, then re-cluster the saved runs.

    python benchmarks/clutter_scenes.py train --seeds 0 1 2            # once: scene, oracle cache, ns-train
    python benchmarks/clutter_scenes.py measure --seeds 0 1 2          # the table, before / after the merge

Each scene is `clutter_scene(seed)` (ilov3splat_ns/synthetic/scene.py: ten objects of eight categories, "red ball"
and "green box" twice, five touching an earlier object, three uncategorised clutter objects, opaque backdrop) at
the CPU size of configs/synthetic/open_backdrop.yaml (24 views 128x128, 8k seed points), trained with the
benchmark's own stages (`ilov3splat_ns.evaluation.benchmark.run_scene_stage`: `ns-train ilov3splat-short`, 600
iterations). `measure` loads each run (`TrainedRun`) and clusters it again with each clustering variant (the
training is shared, so the rows differ only by the clustering), then prints per scene: predicted vs ground-truth
instances, predicted-instance precision at IoU 0.25 / 0.5, worst GT instance IoU, 3D instance mIoU, text
selection mIoU on the eval views, and the share of categories whose query count is right.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Dict, List

import numpy as np

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.evaluation.benchmark import run_scene_stage
from ilov3splat_ns.evaluation.scenes import SceneConfig
from ilov3splat_ns.synthetic.scene import PRESETS

VARIANTS: Dict[str, Dict] = {
    "main": {"merge_fragments": False, "min_instance_fraction": 0.0},
    "merge": {},
}
"""Clustering variants: ClusteringConfig overrides ("main": the clustering before the fragment stage)."""


def scene_name(preset: str, seed: int, size: int = 128) -> str:
    """clutter_s0; a size other than 128 (the CPU size of configs/synthetic/open_backdrop.yaml) is in the name."""
    return f"{preset.replace('-', '_')}_s{seed}" + ("" if size == 128 else f"_{size}px")


def scene_config(preset: str, seed: int, args) -> SceneConfig:
    synthetic = asdict(PRESETS[preset](seed, width=args.size, height=args.size, num_sparse_points=args.seed_points))
    name = scene_name(preset, seed, args.size)
    return SceneConfig(suite="synthetic", scene=name, data=name, preprocess="oracle", method="ilov3splat-short",
                       iterations=args.iterations, min_cluster_size=50, selection_threshold=0.85,
                       synthetic=synthetic)  # fmt: skip


def run_config(name: str, args) -> Path:
    return args.output_dir / name / "runs" / name / "ilov3splat-short" / "run" / "config.yml"


def train(args) -> None:
    for seed in args.seeds:
        scene = scene_config(args.preset, seed, args)
        start = time.perf_counter()
        for stage in ("preprocess", "train"):
            run_scene_stage(stage, scene, args.output_dir / "data", args.output_dir, args.iterations)
        print(f"trained {scene.scene} in {time.perf_counter() - start:.0f} s: {run_config(scene.scene, args)}",
              flush=True)  # fmt: skip


def measure_run(config_path: Path, variants: List[str], overrides: Dict, details: bool) -> List[Dict]:
    """One row per clustering variant of a saved run (the protocols of ns-eval, after clustering again)."""
    from ilov3splat_ns.evaluation.labels import find_point_labels, find_selection_labels
    from ilov3splat_ns.evaluation.protocols import (
        EvaluationSelection,
        SemanticEvalConfig,
        evaluate_instances,
        evaluate_selection,
    )
    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(config_path)
    labels = find_selection_labels(run.scene_dir, [s for s, _ in run.views("all")], [s for s, _ in run.views("eval")])
    points = find_point_labels(run.scene_dir)
    rows = []
    for variant in variants:
        clustering = replace(ClusteringConfig(min_cluster_size=50), **{**VARIANTS[variant], **overrides})
        start = time.perf_counter()
        result = run.clustering(clustering, rebuild=True)  # this code's clustering, not a file saved before
        seconds = time.perf_counter() - start
        settings = SemanticEvalConfig(selection=EvaluationSelection(threshold=0.85), clustering=clustering)
        instances = evaluate_instances(run, points, settings)
        selection = evaluate_selection(run, labels, settings)
        row = {"scene": config_path.parents[2].name, "variant": variant, "gt": instances["num_gt"],
               "predicted": instances["num_predicted"], "precision_25": instances["precision"]["0.25"],
               "precision_50": instances["precision"]["0.5"], "worst_iou": instances["worst_instance"]["iou"],
               "instance_miou": instances["miou"], "selection_miou": selection["miou"],
               "selection_min_iou": selection["worst_pair"]["iou"], "count_right": selection["count_right"],
               "counts": {c: v for c, v in (selection["counts"] or {}).items() if v["error"]},
               "categories": len(selection["counts"] or {}),
               "background": instances["background_predicted"], "unmatched": instances["unmatched"],
               "cluster_s": round(seconds, 2), "num_gaussians": run.num_gaussians}  # fmt: skip
        if details:
            sizes = result.counts.numpy()
            row["sizes"] = {int(k): int(n) for k, n in enumerate(sizes)}
            row["per_instance"] = instances["per_instance"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def fmt(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def measure(args) -> None:
    configs = [run_config(scene_name(args.preset, seed, args.size), args) for seed in args.seeds] + list(args.runs)
    overrides = {}
    for item in args.set:
        key, value = item.split("=", 1)
        overrides[key] = json.loads(value)
    rows = [row for path in configs for row in measure_run(path, args.variants, overrides, args.details)]
    print()
    print("| scene | clustering | instances (predicted / GT) | precision@0.25 | precision@0.5 | worst instance IoU | "
          "3D instance mIoU | selection mIoU (worst pair) | queries counted right | wrong counts |")  # fmt: skip
    print("|" + " --- |" * 10)
    for r in rows:
        wrong = ", ".join(f"{c} {v['predicted']} for {v['gt']}" for c, v in r["counts"].items()) or "–"
        print(f"| {r['scene']} | {r['variant']} | {r['predicted']} / {r['gt']} | {fmt(r['precision_25'])} | "
              f"{fmt(r['precision_50'])} | {fmt(r['worst_iou'])} | {fmt(r['instance_miou'])} | "
              f"{fmt(r['selection_miou'])} ({fmt(r['selection_min_iou'])}) | {fmt(r['count_right'])} | {wrong} |")  # fmt: skip
    for variant in args.variants:
        mine = [r for r in rows if r["variant"] == variant and r["count_right"] is not None]
        if mine:
            right = sum(r["categories"] - len(r["counts"]) for r in mine)
            pairs = sum(r["categories"] for r in mine)
            print(f"{variant}: (scene, category) pairs counted right {right}/{pairs} = {right / pairs:.3f}; precision@0.5 "
                  f"{np.mean([r['precision_50'] for r in mine]):.3f}; 3D mIoU "
                  f"{np.mean([r['instance_miou'] for r in mine]):.3f}; selection mIoU "
                  f"{np.mean([r['selection_miou'] for r in mine]):.3f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=("train", "measure"))
    parser.add_argument("--preset", choices=sorted(PRESETS), default="clutter", help="the generator's preset")
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    parser.add_argument("--runs", type=Path, nargs="*", default=[], help="measure: other runs' config.yml too")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=sorted(VARIANTS))
    parser.add_argument("--set", nargs="*", default=[], help="measure: ClusteringConfig overrides, KEY=JSON")
    parser.add_argument("--details", action="store_true", help="measure: per-instance sizes and matches")
    parser.add_argument("--output-dir", type=Path, default=Path("/tmp/clutter_runs"))
    parser.add_argument("--size", type=int, default=128, help="image width and height")
    parser.add_argument("--seed-points", type=int, default=8000)
    parser.add_argument("--iterations", type=int, default=600)
    args = parser.parse_args()
    args.output_dir = args.output_dir.resolve()
    if args.stage == "train":
        train(args)
    else:
        measure(args)


if __name__ == "__main__":
    main()
