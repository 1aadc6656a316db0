"""The Ilov3Splat pipeline: nerfstudio's VanillaPipeline whose `ns-eval` also reports the semantic metrics.

`get_average_eval_image_metrics` returns nerfstudio's photometric metrics unchanged and, when the scene carries
labels (`evaluation.labels`), adds next to them

    selection_miou, selection_macc, selection_pairs     3D object selection (LERF-OVS labels or instance maps)
    selection_ious {frame: {category: IoU}}, selection_per_category {category: mean IoU}
    instance_miou, instance_macc, instance_count        class-agnostic instances (ScanNet or gt_points.npz)
    instance_predicted, instance_precision_25, instance_precision_50, instance_unmatched {threshold: ids}
                                                        predictions matching no GT instance (fragments, floaters)
    selection_count_right, selection_counts {category: {predicted, gt, error}}
                                                        instances each query answers vs the truth (instance maps)

and per view, not only means (the worst view is what an open backdrop or floaters ruin):

    per_view {frame: {psnr, ssim, ...}}, psnr_min, psnr_min_view          every eval image's photometric metrics
    selection_per_view {frame: mIoU}, selection_worst_view, selection_worst_view_miou, selection_min_iou
    instance_min_iou, instance_worst                                      the worst GT instance

(`psnr_min` also at the trainer's evaluations; the per-view dictionaries and names only in `ns-eval`.)
With `--render-output-path DIR`, each labelled frame's selection masks go to DIR/selection/<frame>/<category>.png
(GT | selection | overlap). Without labels, or for a model without semantic heads, it is VanillaPipeline's.
During training (the trainer passes a step) the semantic metrics are off unless asked for: clustering costs
seconds to minutes.

The pipeline also carries the viewer's query panel (`viewer/panel.py`): nerfstudio's viewer collects its elements
from the pipeline object (as GARField's pipeline does), and the panel adds its outputs to the model's viewer renders
through the model's `camera_output_hook`. The model itself imports neither the viewer nor the queries.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type

from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils.rich_utils import CONSOLE

from ilov3splat_ns.evaluation.protocols import SemanticEvalConfig, evaluate_instances, evaluate_selection
from ilov3splat_ns.trained_run import check_run_for_nerfstudio
from ilov3splat_ns.utils.cli import nerfstudio_boundary, under_nerfstudio_cli
from ilov3splat_ns.utils.run_lock import hold_run_folder
from ilov3splat_ns.viewer.panel import QueryPanel


@dataclass
class Ilov3SplatPipelineConfig(VanillaPipelineConfig):
    """VanillaPipeline whose evaluation adds the semantic metrics when the scene carries labels."""

    _target: Type = field(default_factory=lambda: Ilov3SplatPipeline)
    semantic_metrics: bool = True
    """ns-eval: add the 3D selection and instance metrics when the scene carries labels."""
    semantic_metrics_during_training: bool = False
    """Also compute them at the trainer's all-images evaluations (clusters the Gaussians each time)."""
    semantic_eval: SemanticEvalConfig = field(default_factory=SemanticEvalConfig)
    """Labels, thresholds and clustering of the semantic metrics."""


def semantic_metrics(pipeline, config: SemanticEvalConfig, output_path: Optional[Path] = None) -> Dict:
    """The semantic metrics of a pipeline's scene as flat `ns-eval` entries ({} without labels or semantics)."""
    from ilov3splat_ns.evaluation.labels import find_point_labels, find_selection_labels
    from ilov3splat_ns.trained_run import TrainedRun

    if not getattr(pipeline.model, "has_semantics", False):
        return {}
    run = TrainedRun(pipeline)
    all_stems = [stem for stem, _ in run.views("all")]
    eval_stems = [stem for stem, _ in run.views("eval")]
    selection = find_selection_labels(run.scene_dir, all_stems, eval_stems, config.labels)
    points = find_point_labels(run.scene_dir, config.gt_points, config.exclude_classes)
    metrics: Dict = {}
    if selection is not None:
        mask_dir = Path(output_path) / "selection" if output_path is not None else None
        result = evaluate_selection(run, selection, config, mask_dir=mask_dir)
        ious: Dict[str, Dict[str, float]] = {}
        for pair in result["pairs"]:
            ious.setdefault(pair["view"], {})[pair["category"]] = pair["iou"]
        metrics.update(selection_miou=result["miou"], selection_macc=result["macc"], selection_pairs=result["count"],
                       selection_ious=ious, selection_per_category=result["per_category"],
                       selection_per_view=result["per_view"])  # fmt: skip
        if result["worst_view"] is not None:
            metrics.update(selection_worst_view=result["worst_view"]["view"],
                           selection_worst_view_miou=result["worst_view"]["miou"],
                           selection_min_iou=result["worst_pair"]["iou"])  # fmt: skip
        counted = ""
        if result["counts"] is not None:
            metrics.update(selection_count_right=result["count_right"], selection_counts=result["counts"])
            wrong = [f"{c} {v['predicted']} for {v['gt']}" for c, v in result["counts"].items() if v["error"]]
            counted = f"; instance count right for {result['count_right']:.0%} of the queries" + (
                f" ({', '.join(wrong)})" if wrong else "")  # fmt: skip
        CONSOLE.print(f"3D object selection ({result['source']}, {result['count']} (frame, category) pairs): "
                      f"mIoU {result['miou']:.4f}, mAcc@{config.iou_threshold} {result['macc']:.4f}{counted}")  # fmt: skip
    if points is not None:
        result = evaluate_instances(run, points, config)
        metrics.update(instance_miou=result["miou"], instance_macc=result["macc"], instance_count=result["count"],
                       instance_predicted=result["num_predicted"], instance_unmatched=result["unmatched"])  # fmt: skip
        metrics.update({f"instance_precision_{round(100 * float(t))}": v for t, v in result["precision"].items()})
        if result["worst_instance"] is not None:
            metrics.update(instance_min_iou=result["worst_instance"]["iou"], instance_worst=result["worst_instance"])
        precision = ", ".join(f"@{t} {v:.3f}" for t, v in result["precision"].items())
        CONSOLE.print(f"class-agnostic instances ({result['source']}, {result['count']} GT instances, "
                      f"{result['num_predicted']} predicted): mIoU {result['miou']:.4f}, "
                      f"mAcc@{config.iou_threshold} {result['macc']:.4f}, worst instance "
                      f"{result['worst_instance']['iou']:.3f}, precision {precision}")  # fmt: skip
    return metrics


def per_view_photometric(dataset, per_view: List[Tuple[int, Dict[str, float]]], names: bool = True) -> Dict:
    """{"psnr_min"} and, with names, {"per_view": {frame: metrics}, "psnr_min_view"} from (image index, metrics)
    pairs of a dataset's images ({} without images or PSNR). Frames are the image files' stems."""
    scored = [(idx, m) for idx, m in per_view if "psnr" in m]
    if not scored:
        return {}
    idx, worst = min(scored, key=lambda item: item[1]["psnr"])
    stem = lambda i: Path(dataset.image_filenames[i]).stem  # noqa: E731
    out: Dict = {"psnr_min": worst["psnr"]}
    if names:
        keep = ("num_rays_per_sec", "fps")  # timings, not scores
        out["per_view"] = {stem(i): {k: v for k, v in m.items() if k not in keep} for i, m in per_view}
        out["psnr_min_view"] = stem(idx)
    return out


class Ilov3SplatPipeline(VanillaPipeline):
    """VanillaPipeline plus the semantic metrics in `get_average_eval_image_metrics` (module docstring)."""

    config: Ilov3SplatPipelineConfig

    def __init__(self, config: Ilov3SplatPipelineConfig, device, test_mode="val", *args, **kwargs) -> None:
        if test_mode in ("test", "inference"):  # ns-eval, ns-viewer, ns-render: a copied run or damaged checkpoint
            with nerfstudio_boundary():
                check_run_for_nerfstudio(sys.argv if under_nerfstudio_cli() else ())
        super().__init__(config, device, test_mode, *args, **kwargs)
        # The viewer's query panel; nerfstudio's viewer names its folder after this attribute ("Ilov3Splat").
        self.Ilov3Splat = QueryPanel()
        self.model.camera_output_hook = self.Ilov3Splat.camera_outputs

    def get_training_callbacks(self, training_callback_attributes):
        trainer = getattr(training_callback_attributes, "trainer", None)
        if trainer is not None:  # ns-train: one writer per run folder, held until the process ends
            with nerfstudio_boundary():
                hold_run_folder(trainer.base_dir, "ns-train")
        # the query panel's: its clustering follows densification, its reads of the model run between iterations
        return super().get_training_callbacks(training_callback_attributes) + self.Ilov3Splat.training_callbacks()

    def get_average_eval_image_metrics(
        self, step: Optional[int] = None, output_path: Optional[Path] = None, get_std: bool = False
    ):
        per_view: List[Tuple[int, Dict[str, float]]] = []
        model = self.model
        score_image = model.get_image_metrics_and_images

        def recording(outputs, batch):  # nerfstudio averages the per-image metrics away: keep them
            image_metrics, images = score_image(outputs, batch)
            per_view.append((int(batch["image_idx"]), {k: float(v) for k, v in image_metrics.items()}))
            return image_metrics, images

        model.get_image_metrics_and_images = recording  # type: ignore[method-assign]
        try:
            metrics = super().get_average_eval_image_metrics(step=step, output_path=output_path, get_std=get_std)
        finally:
            del model.get_image_metrics_and_images
        metrics.update(per_view_photometric(self.datamanager.eval_dataset, per_view, names=step is None))
        if not self.config.semantic_metrics or (step is not None and not self.config.semantic_metrics_during_training):
            return metrics
        with nerfstudio_boundary():
            metrics.update(semantic_metrics(self, self.config.semantic_eval, output_path))
        return metrics
