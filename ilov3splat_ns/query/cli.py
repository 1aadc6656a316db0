"""Command-line tools on trained runs.

    ilov3splat-query --load-config RUN/config.yml "red toy chair" "mug"
    ilov3splat-eval-instances --load-config RUN/config.yml --gt SCENE/gt_points.npz
    ilov3splat-eval-selection --load-config RUN/config.yml

Each reads the run through `TrainedRun`: the text encoder is the one the run's semantic cache recorded, the
clustering is the one saved beside the checkpoint. Bad input (missing run, empty text, a run without instance
features, missing ground truth) prints `error: <one line>` and exits 2. Outputs are written atomically.
"""

from __future__ import annotations

import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple

import numpy as np
import torch
import tyro

from ilov3splat_ns.encoders.base import TextEncoder
from ilov3splat_ns.formats.ground_truth import load_ground_truth
from ilov3splat_ns.query.clustering import ClusteringConfig
from ilov3splat_ns.query.metrics import format_score
from ilov3splat_ns.query.scene_query import (
    DEFAULT_MIN_SCORE,
    QueryError,
    answer_queries,
    render_instances,
    render_selection,
    write_json,
    write_selection_ply,
)
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.cli import run_cli


@dataclass
class TextEncoderOptions:
    """The text encoder: by default the one the run's semantic cache recorded (nothing to choose)."""

    kind: Literal["auto", "oracle", "clip"] = "auto"
    """auto: the run's own encoder; oracle / clip only assert which kind it must be."""
    clip_model: Optional[str] = None
    """Only asserts the run's open_clip model (the run records it)."""
    clip_pretrained: Optional[str] = None
    """A local checkpoint file (or tag) of the run's CLIP model, used instead of the recorded weights (e.g. offline)."""


def _encoder(run: TrainedRun, options: TextEncoderOptions) -> TextEncoder:
    spec = run.semantics.text_encoder
    if options.kind != "auto" and options.kind != spec.kind:
        raise QueryError(f"--text.kind {options.kind}: the run was trained with {spec.describe()}; drop the flag")
    if options.clip_model is not None and options.clip_model != spec.model:
        raise QueryError(f"--text.clip-model {options.clip_model}: the run was trained with {spec.describe()}; drop "
                         f"the flag")  # fmt: skip
    return run.text_encoder(options.clip_pretrained)


def _check_threshold(flag: str, value: float, low: float, high: float) -> None:
    if not math.isfinite(value) or not low <= value <= high:
        raise QueryError(f"{flag} {value}: must be a number in [{low}, {high}]")


@dataclass
class QueryConfig:
    """Select the instances matching text queries; write masks, a PLY and a JSON summary."""

    queries: tyro.conf.Positional[Tuple[str, ...]] = ()
    """Text queries, e.g. "red toy chair"."""
    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    negatives: Tuple[str, ...] = ()
    """Negative prompts: clusters closer to one of these than to the query are dropped."""
    threshold: float = 0.85
    """Keep clusters with mean relevancy >= threshold (absolute) or >= threshold x the best (relative)."""
    threshold_mode: Literal["relative", "absolute"] = "relative"
    """How threshold is read (authors' settings: relative 0.85)."""
    min_score: float = DEFAULT_MIN_SCORE
    """Clusters below this mean relevancy never match (0.5 is a tie with the canonical negatives "object", ...)."""
    score_level: Literal["instance", "semantic"] = "instance"
    """Score instances, or stage-1 clusters returning all their instances (the paper's order)."""
    output_dir: Optional[Path] = None
    """Output folder; default RUN/queries/."""
    masks: Literal["eval", "none"] = "eval"
    """Write the rendered selection mask of each eval camera."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings (cached per checkpoint and settings)."""
    text: TextEncoderOptions = field(default_factory=TextEncoderOptions)
    """Text encoder."""


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60] or "query"


def run_query(config: QueryConfig) -> Dict:
    """`ilov3splat-query`; returns the JSON summary."""
    from ilov3splat_ns.query.export import write_mask_png

    if not config.queries or any(not q.strip() for q in config.queries):
        raise QueryError('empty query text: pass one or more non-empty queries, e.g. ilov3splat-query '
                         '--load-config RUN/config.yml "red toy chair"')  # fmt: skip
    _check_threshold("--threshold", config.threshold, 0.0, 1.0)
    _check_threshold("--min-score", config.min_score, 0.0, 1.0)
    run = TrainedRun.load(config.load_config)
    out = config.output_dir or config.load_config.parent / "queries"
    start = time.perf_counter()
    instances = run.clustering(config.clustering)
    cluster_s = time.perf_counter() - start
    start = time.perf_counter()
    results = answer_queries(run, list(config.queries), _encoder(run, config.text), config.negatives,
                             config.threshold, config.threshold_mode, clustering=config.clustering,
                             min_score=config.min_score, score_level=config.score_level)  # fmt: skip
    query_s = time.perf_counter() - start
    summary: Dict = {"config": str(config.load_config), "checkpoint": str(run.checkpoint),
                     "text_encoder": run.semantics.text_encoder.describe(),
                     "num_gaussians": run.num_gaussians, "num_instances": instances.num_instances,
                     "clustering_s": round(cluster_s, 3), "query_s": round(query_s, 3), "queries": []}  # fmt: skip
    for result in results:
        entry = result.summary()
        name = _slug(result.text)
        if not result.selection.is_empty:
            entry["ply"] = str(out / f"{name}.ply")
            write_selection_ply(run, out / f"{name}.ply", result.selection.mask)
            if config.masks == "eval":
                for stem, mask in render_selection(run, result.selection.mask).items():
                    write_mask_png(out / name / f"{stem}.png", mask)
                entry["masks"] = str(out / name)
        summary["queries"].append(entry)
        found = ", ".join(f"#{i['id']} ({i['num_gaussians']} Gaussians, score {format_score(i['score'])})"
                          for i in entry["instances"])  # fmt: skip
        print(f"{result.text!r}: " + (f"{len(entry['instances'])} instance(s): {found}" if found else "no match"))
    write_json(out / "summary.json", summary)
    print(f"Summary: {out / 'summary.json'}")
    return summary


@dataclass
class EvalInstancesConfig:
    """Class-agnostic 3D instance segmentation against labelled GT points (docs/instances.md)."""

    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    gt: Optional[Path] = None
    """gt_points.npz (points [M,3] in the scene's frame, instance [M]); default SCENE/gt_points.npz."""
    output_path: Optional[Path] = None
    """JSON results; default RUN/eval_instances.json."""
    iou_threshold: float = 0.25
    """mAcc counts GT instances with IoU above this."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings."""
    write_renders: bool = True
    """Also write per-instance colour renders of the eval views to RUN/instances/."""


def eval_instances(config: EvalInstancesConfig) -> Dict:
    """`ilov3splat-eval-instances`."""
    from PIL import Image

    from ilov3splat_ns.query.metrics import instance_segmentation_scores, labels_at_points, map_gt_points_to_gaussians
    from ilov3splat_ns.utils.io import atomic_open

    run = TrainedRun.load(config.load_config)
    gt_path = config.gt or run.scene_dir / "gt_points.npz"
    if not gt_path.is_file():
        raise QueryError(f"--gt {gt_path}: no such file; pass a gt_points.npz (docs/ground_truth.md)")
    try:
        with np.load(gt_path, allow_pickle=False) as gt:
            points, instance = gt["points"], gt["instance"]
    except (OSError, ValueError, KeyError) as err:
        raise QueryError(f"--gt {gt_path}: not a gt_points.npz with 'points' and 'instance' ({err})") from None
    labels = run.clustering(config.clustering).labels.numpy()
    nearest = map_gt_points_to_gaussians(points, run.gaussians_in_scene_frame())
    scores = instance_segmentation_scores(labels_at_points(labels, nearest), instance, config.iou_threshold)
    results = {"config": str(config.load_config), "gt": str(gt_path), "miou": scores.miou, "macc": scores.macc,
               "iou_threshold": config.iou_threshold, "num_predicted": int(labels.max() + 1),
               "num_gt": len(scores.gt_ids),
               "per_instance": {int(g): {"iou": float(i), "matched": int(m)}
                                for g, i, m in zip(scores.gt_ids, scores.best_iou, scores.matched_pred)}}  # fmt: skip
    write_json(config.output_path or config.load_config.parent / "eval_instances.json", results)
    if config.write_renders:
        for stem, image in render_instances(run, labels).items():
            with atomic_open(config.load_config.parent / "instances" / f"{stem}.png") as f:
                Image.fromarray(image).save(f, format="PNG")
    print(f"instance segmentation: mIoU {format_score(scores.miou, 4)}, mAcc@{config.iou_threshold} "
          f"{format_score(scores.macc, 4)} over "
          f"{len(scores.gt_ids)} GT instances ({int(labels.max() + 1)} predicted)")  # fmt: skip
    return results


@dataclass
class EvalSelectionConfig:
    """Text selection IoU against SCENE/instances/*.png of the eval views: one query per category."""

    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    output_path: Optional[Path] = None
    """JSON results; default RUN/eval_selection.json."""
    threshold: float = 0.85
    """Relative selection threshold (see ilov3splat-query)."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings."""
    text: TextEncoderOptions = field(default_factory=TextEncoderOptions)
    """Text encoder."""


def eval_selection(config: EvalSelectionConfig) -> Dict:
    """`ilov3splat-eval-selection`: per (eval view, category) IoU, then mIoU and mAcc@0.25."""
    from ilov3splat_ns.query.metrics import mask_iou, selection_scores

    _check_threshold("--threshold", config.threshold, 0.0, 1.0)
    run = TrainedRun.load(config.load_config)
    gt = load_ground_truth(run.scene_dir, require_points=False)
    categories = list(gt.categories)
    results = answer_queries(run, categories, _encoder(run, config.text), threshold=config.threshold,
                             clustering=config.clustering)  # fmt: skip
    # Every category's selection in one render per view, and each view's instance map read once.
    rendered = render_selection(run, torch.stack([result.selection.mask for result in results], dim=-1))
    instance_maps = {stem: gt.instance_map(stem) for stem in rendered}
    for stem, masks in rendered.items():
        if instance_maps[stem].shape != masks.shape[:2]:
            raise QueryError(f"instances/{stem}.png is {instance_maps[stem].shape} but the render is {masks.shape[:2]}")
    pairs: List[Dict] = []
    for q, category in enumerate(categories):
        ids = list(gt.instances_of_category(category))
        for stem, masks in rendered.items():
            target = np.isin(instance_maps[stem], ids)
            if not target.any():
                continue  # category not visible in this view
            pairs.append({"view": stem, "category": category, "iou": mask_iou(masks[..., q], target)})
    scores = selection_scores([p["iou"] for p in pairs])
    per_category = {c: float(np.mean([p["iou"] for p in pairs if p["category"] == c] or [0.0])) for c in categories}
    output = {"config": str(config.load_config), "miou": scores.miou, "macc": scores.macc, "pairs": pairs,
              "per_category": per_category}  # fmt: skip
    write_json(config.output_path or config.load_config.parent / "eval_selection.json", output)
    print(f"text selection: mIoU {format_score(scores.miou, 4)}, mAcc@0.25 {format_score(scores.macc, 4)} over "
          f"{scores.count} (view, category) pairs; "
          + ", ".join(f"{c} {format_score(v)}" for c, v in per_category.items()))  # fmt: skip
    return output


def query_entrypoint() -> None:
    run_cli(run_query, QueryConfig)


def eval_instances_entrypoint() -> None:
    run_cli(eval_instances, EvalInstancesConfig)


def eval_selection_entrypoint() -> None:
    run_cli(eval_selection, EvalSelectionConfig)


if __name__ == "__main__":
    {"query": query_entrypoint, "eval-instances": eval_instances_entrypoint,
     "eval-selection": eval_selection_entrypoint}[sys.argv.pop(1)]()  # fmt: skip
