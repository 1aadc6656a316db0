"""Command-line tools on trained runs.

    ilov3splat-query --load-config RUN/config.yml "red toy chair" "mug"
    ilov3splat-query --map MAP/ "red mug"         (an exported object map alone: no checkpoint, docs/object_map.md)
    ilov3splat-eval-instances --load-config RUN/config.yml --gt SCENE/gt_points.npz
    ilov3splat-eval-selection --load-config RUN/config.yml

Each reads the run through `TrainedRun`: the text encoder is the one the run's semantic cache recorded, the
clustering is the one saved beside the checkpoint. Bad input (missing run, empty text, a run without instance
features, missing ground truth) prints `error: <one line>` and exits 2. Outputs are written atomically.
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Literal, Optional, Tuple

import numpy as np
import tyro

from ilov3splat_ns.encoders.base import TextEncoder
from ilov3splat_ns.formats.scannet import SCANNET_EXCLUDED_CLASSES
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
from ilov3splat_ns.utils.io import check_output_dir
from ilov3splat_ns.utils.owned_folder import claim_output_folder

QUERY_COMMAND = "ilov3splat-query"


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
    map: Optional[Path] = None
    """Answer from an exported object map folder instead of the run (ilov3splat-export-map); writes MAP/queries/."""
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


def claim_query_folder(folder: Path) -> Path:
    """The answers' folder, refused unless new, empty or earlier answers (summary.json and PLYs are replaced)."""
    return claim_output_folder(folder, QUERY_COMMAND, legacy=_holds_answers)


def _holds_answers(folder: Path) -> bool:
    """Answers written before folders carried an ownership marker: a summary.json with a 'queries' list."""
    try:
        return isinstance(json.loads((folder / "summary.json").read_text(encoding="utf8")).get("queries"), list)
    except (OSError, ValueError, AttributeError):
        return False


def run_query(config: QueryConfig) -> Dict:
    """`ilov3splat-query`; returns the JSON summary."""
    from ilov3splat_ns.query.export import write_mask_png

    if not config.queries or any(not q.strip() for q in config.queries):
        raise QueryError('empty query text: pass one or more non-empty queries, e.g. ilov3splat-query '
                         '--load-config RUN/config.yml "red toy chair"')  # fmt: skip
    _check_threshold("--threshold", config.threshold, 0.0, 1.0)
    _check_threshold("--min-score", config.min_score, 0.0, 1.0)
    if config.map is not None:
        return _run_map_query(config)
    out = config.output_dir or config.load_config.parent / "queries"
    if config.load_config.is_file():
        claim_query_folder(out)  # another's folder, a file, a read-only or full folder: before loading, clustering
    run = TrainedRun.load(config.load_config)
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
        answer = f"{len(entry['instances'])} instance(s): {found}" if found else "no match"
        if instances.num_instances == 0:
            answer = "no instances (the clustering found none; train longer or lower --clustering.min-cluster-size)"
        print(f"{result.text!r}: {answer}")
    write_json(out / "summary.json", summary)
    print(f"Summary: {out / 'summary.json'}")
    return summary


def _run_map_query(config: QueryConfig) -> Dict:
    """`ilov3splat-query --map MAP/`: the map and its text encoder only (no checkpoint, no nerfstudio)."""
    from ilov3splat_ns.object_map import ObjectMap

    object_map = ObjectMap.load(config.map)
    out = claim_query_folder(config.output_dir or config.map / "queries")
    spec = object_map.manifest.text_encoder
    if config.text.kind not in ("auto", spec.kind) or config.text.clip_model not in (None, spec.model):
        raise QueryError(f"--text.*: the map was exported with {spec.describe()}; drop the flag")
    if config.text.clip_pretrained is not None:
        object_map.text_encoder(config.text.clip_pretrained)
    start = time.perf_counter()
    results = object_map.query(list(config.queries), config.negatives, config.threshold, config.threshold_mode,
                               config.min_score, config.score_level)  # fmt: skip
    summary: Dict = {"map": str(config.map), "text_encoder": spec.describe(), "num_objects": len(object_map),
                     "query_s": round(time.perf_counter() - start, 4),
                     "queries": [result.summary() for result in results]}  # fmt: skip
    for result in results:
        found = ", ".join(f"#{m.object.id} ({m.object.labels[0][0] if m.object.labels else '-'}, score "
                          f"{m.score:.3f}, centroid {np.round(m.object.centroid, 3).tolist()})"
                          for m in result.matches)  # fmt: skip
        print(f"{result.text!r}: " + (f"{len(result.matches)} object(s): {found}" if found else "no match"))
    write_json(out / "summary.json", summary)
    print(f"Summary: {out / 'summary.json'}")
    return summary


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

    from ilov3splat_ns.evaluation.labels import find_point_labels
    from ilov3splat_ns.evaluation.protocols import SemanticEvalConfig, evaluate_instances
    from ilov3splat_ns.utils.io import atomic_open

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
                           f"{format_score(results['worst_instance']['iou'])})" if results["worst_instance"] else ""))  # fmt: skip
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
    threshold: float = 0.85
    """Relative selection threshold (see ilov3splat-query)."""
    iou_threshold: float = 0.25
    """mAcc counts pairs with IoU above this."""
    masks_dir: Optional[Path] = None
    """Write each (frame, category) pair's GT | selection | overlap PNG here (a new folder, or one it wrote)."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings."""
    text: TextEncoderOptions = field(default_factory=TextEncoderOptions)
    """Text encoder."""


def eval_selection(config: EvalSelectionConfig) -> Dict:
    """`ilov3splat-eval-selection`: `evaluation.protocols.evaluate_selection` on the run's labelled frames."""
    from ilov3splat_ns.evaluation.labels import find_selection_labels
    from ilov3splat_ns.evaluation.protocols import SemanticEvalConfig, evaluate_selection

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
    settings = SemanticEvalConfig(labels=config.labels, selection_threshold=config.threshold,
                                  iou_threshold=config.iou_threshold, clustering=config.clustering)  # fmt: skip
    result = evaluate_selection(run, labels, settings, _encoder(run, config.text), config.masks_dir)
    output = {"config": str(config.load_config), **result}
    write_json(config.output_path or config.load_config.parent / "eval_selection.json", output)
    print(f"text selection: mIoU {format_score(result['miou'], 4)}, mAcc@{config.iou_threshold} "
          f"{format_score(result['macc'], 4)} over {result['count']} (view, category) pairs; "
          + ", ".join(f"{c} {format_score(v)}" for c, v in result["per_category"].items()))  # fmt: skip
    if result["worst_view"] is not None:
        worst = result["worst_pair"]
        print("per view: " + ", ".join(f"{v} {format_score(m)}" for v, m in result["per_view"].items())
              + f"; worst view {result['worst_view']['view']} ({format_score(result['worst_view']['miou'])}), worst "
              f"pair {worst['view']} / {worst['category']} ({format_score(worst['iou'])})")  # fmt: skip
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
