"""The evaluation console scripts on a trained run (docs/evaluation.md).

    ilov3splat-eval-instances --load-config RUN/config.yml --gt SCENE/gt_points.npz
    ilov3splat-eval-selection --load-config RUN/config.yml

Each reads the run through `TrainedRun` and scores it with `evaluation.protocols` (the protocols `ns-eval` and
`ilov3splat-benchmark` run). Bad input (missing run, a run without instance features, missing ground truth or
labels) prints `error: <one line>` and exits 2. Outputs are written atomically.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Tuple

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.evaluation.labels import find_point_labels, find_selection_labels
from ilov3splat_ns.evaluation.metrics import format_score
from ilov3splat_ns.evaluation.protocols import (
    EvaluationSelection,
    SemanticEvalConfig,
    evaluate_instances,
    evaluate_selection,
)
from ilov3splat_ns.formats.scannet import SCANNET_EXCLUDED_CLASSES
from ilov3splat_ns.query.scene_query import (
    QueryError,
    TextEncoderOptions,
    render_instances,
    run_text_encoder,
    write_json,
)
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.io import atomic_open, check_output_dir
from ilov3splat_ns.utils.owned_folder import claim_output_folder


def _check_threshold(flag: str, value: float, low: float, high: float) -> None:
    if not math.isfinite(value) or not low <= value <= high:
        raise QueryError(f"{flag} {value}: must be a number in [{low}, {high}]")


@dataclass
class EvalInstancesConfig:
    """Class-agnostic 3D instance segmentation against labelled GT points (docs/evaluation.md)."""

    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    gt: Optional[Path] = None
    """gt_points.npz (points [M,3] in the scene's frame, instance [M]); default: the scene's ScanNet annotation
    files, else SCENE/gt_points.npz."""
    output_path: Optional[Path] = None
    """JSON results; default RUN/eval_instances.json."""
    iou_threshold: float = 0.25
    """mAcc counts GT instances with IoU above this."""
    exclude_classes: Tuple[str, ...] = SCANNET_EXCLUDED_CLASSES
    """ScanNet classes that count as background, not GT instances."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings."""
    write_renders: bool = True
    """Also write per-instance colour renders of the eval views to RUN/instances/."""


def eval_instances(config: EvalInstancesConfig) -> Dict:
    """`ilov3splat-eval-instances`: `evaluation.protocols.evaluate_instances` on the run's scene."""
    from PIL import Image

    _check_threshold("--iou-threshold", config.iou_threshold, 0.0, 1.0)
    output_path = config.output_path or config.load_config.parent / "eval_instances.json"
    if config.gt is not None and not config.gt.is_file():
        raise QueryError(f"--gt {config.gt}: no such file; pass a gt_points.npz (docs/ground_truth.md)")
    if config.load_config.is_file():
        check_output_dir(output_path.parent)
        if config.write_renders:
            check_output_dir(config.load_config.parent / "instances")
    run = TrainedRun.load(config.load_config)
    points = find_point_labels(run.scene_dir, config.gt, config.exclude_classes)
    if points is None:
        raise QueryError(f"--gt: {run.scene_dir} has no gt_points.npz and no ScanNet annotation files; pass a "
                         f"gt_points.npz (docs/ground_truth.md)")  # fmt: skip
    settings = SemanticEvalConfig(gt_points=config.gt, exclude_classes=config.exclude_classes,
                                  iou_threshold=config.iou_threshold, clustering=config.clustering)  # fmt: skip
    results = {"config": str(config.load_config), **evaluate_instances(run, points, settings)}
    write_json(config.output_path or config.load_config.parent / "eval_instances.json", results)
    if config.write_renders:
        labels = run.clustering(config.clustering).labels.numpy()
        for stem, image in render_instances(run, labels).items():
            with atomic_open(config.load_config.parent / "instances" / f"{stem}.png") as f:
                Image.fromarray(image).save(f, format="PNG")
    print(f"instance segmentation: mIoU {format_score(results['miou'], 4)}, mAcc@{config.iou_threshold} "
          f"{format_score(results['macc'], 4)} over {results['num_gt']} GT instances ({results['num_predicted']} "
          f"predicted)" + (f"; worst GT instance {results['worst_instance']['instance']} (IoU "
                           f"{format_score(results['worst_instance']['iou'])})" if results["worst_instance"] else "")
          + "; predicted-instance precision " + ", ".join(f"@{t} {format_score(v)}" for t, v in
                                                          results["precision"].items()))  # fmt: skip
    return results


@dataclass
class EvalSelectionConfig:
    """Text selection IoU per (labelled frame, category): one query per category (docs/evaluation.md)."""

    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    output_path: Optional[Path] = None
    """JSON results; default RUN/eval_selection.json."""
    labels: Optional[Path] = None
    """LERF-OVS label folder (label/<scene>/); default: SCENE/label/ or SCENE/../label/<scene>/, else the eval
    views' SCENE/instances/*.png."""
    threshold: float = EvaluationSelection.threshold
    """Relative selection threshold (see ilov3splat-query)."""
    iou_threshold: float = 0.25
    """mAcc counts pairs with IoU above this."""
    masks_dir: Optional[Path] = None
    """Write each (frame, category) pair's GT | selection | overlap PNG here."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings."""
    text: TextEncoderOptions = field(default_factory=TextEncoderOptions)
    """Text encoder."""


def eval_selection(config: EvalSelectionConfig) -> Dict:
    """`ilov3splat-eval-selection`: `evaluation.protocols.evaluate_selection` on the run's labelled frames."""
    _check_threshold("--threshold", config.threshold, 0.0, 1.0)
    output_path = config.output_path or config.load_config.parent / "eval_selection.json"
    if config.load_config.is_file():
        check_output_dir(output_path.parent)
        if config.masks_dir is not None:  # replaces PNGs by name: only in a folder of its own
            claim_output_folder(config.masks_dir, "ilov3splat-eval-selection", flag="--masks-dir")
    run = TrainedRun.load(config.load_config)
    labels = find_selection_labels(run.scene_dir, [s for s, _ in run.views("all")], [s for s, _ in run.views("eval")],
                                   config.labels)  # fmt: skip
    if labels is None:
        raise QueryError(f"--labels: {run.scene_dir} has no LERF-OVS label folder and no instances.json; pass "
                         f"--labels label/<scene>/ (docs/evaluation.md)")  # fmt: skip
    settings = SemanticEvalConfig(labels=config.labels, selection=EvaluationSelection(threshold=config.threshold),
                                  iou_threshold=config.iou_threshold, clustering=config.clustering)  # fmt: skip
    result = evaluate_selection(run, labels, settings, run_text_encoder(run, config.text), config.masks_dir)
    output = {"config": str(config.load_config), **result}
    write_json(config.output_path or config.load_config.parent / "eval_selection.json", output)
    print(f"text selection: mIoU {format_score(result['miou'], 4)}, mAcc@{config.iou_threshold} "
          f"{format_score(result['macc'], 4)} over {result['count']} (view, category) pairs; "
          + ", ".join(f"{c} {format_score(v)}" for c, v in result["per_category"].items()))  # fmt: skip
    if result["counts"] is not None:
        print(f"instance counts: right for {format_score(result['count_right'])} of the categories; "
              + ", ".join(f"{c} {v['predicted']} (GT {v['gt']})" for c, v in result["counts"].items()))  # fmt: skip
    if result["worst_view"] is not None:
        worst = result["worst_pair"]
        print("per view: " + ", ".join(f"{v} {format_score(m)}" for v, m in result["per_view"].items())
              + f"; worst view {result['worst_view']['view']} ({format_score(result['worst_view']['miou'])}), worst "
              f"pair {worst['view']} / {worst['category']} ({format_score(worst['iou'])})")  # fmt: skip
    return output


def eval_instances_entrypoint() -> None:
    run_cli(eval_instances, EvalInstancesConfig)


def eval_selection_entrypoint() -> None:
    run_cli(eval_selection, EvalSelectionConfig)


if __name__ == "__main__":
    {"eval-instances": eval_instances_entrypoint, "eval-selection": eval_selection_entrypoint}[sys.argv.pop(1)]()
