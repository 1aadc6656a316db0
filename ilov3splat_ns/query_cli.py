"""`ilov3splat-query`: text queries on a trained run, or on an exported object map alone.

    ilov3splat-query --load-config RUN/config.yml "red toy chair" "mug"
    ilov3splat-query --map MAP/ "red mug"         (an exported object map alone: no checkpoint, docs/object_map.md)

A run is read through `TrainedRun`: the text encoder is the one the run's semantic cache recorded, the clustering
is the one saved beside the checkpoint. It sits above `query/` and `object_map/` because it answers from either.
Bad input (missing run, empty text, a run without instance features) prints `error: <one line>` and exits 2.
Outputs are written atomically. The evaluation scripts are in `ilov3splat_ns.evaluation.cli`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Dict, Literal, Optional, Tuple

import numpy as np
import tyro

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.evaluation.metrics import format_score
from ilov3splat_ns.query.scene_query import (
    QueryError,
    TextEncoderOptions,
    answer_queries,
    render_selection,
    run_text_encoder,
    write_json,
    write_selection_ply,
)
from ilov3splat_ns.query.selection import SelectionConfig
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.io import file_slug
from ilov3splat_ns.utils.owned_folder import claim_output_folder

QUERY_COMMAND = "ilov3splat-query"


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
    selection: Annotated[SelectionConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=SelectionConfig)
    """Which clusters are kept: --threshold, --threshold-mode, --min-score, --score-level."""
    output_dir: Optional[Path] = None
    """Output folder; default RUN/queries/."""
    masks: Literal["eval", "none"] = "eval"
    """Write the rendered selection mask of each eval camera."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings (cached per checkpoint and settings)."""
    text: TextEncoderOptions = field(default_factory=TextEncoderOptions)
    """Text encoder."""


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
    config.selection.check(QueryError)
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
    results = answer_queries(run, list(config.queries), run_text_encoder(run, config.text), config.negatives,
                             config.selection, clustering=config.clustering)  # fmt: skip
    query_s = time.perf_counter() - start
    summary: Dict = {"config": str(config.load_config), "checkpoint": str(run.checkpoint),
                     "text_encoder": run.semantics.text_encoder.describe(),
                     "num_gaussians": run.num_gaussians, "num_instances": instances.num_instances,
                     "clustering_s": round(cluster_s, 3), "query_s": round(query_s, 3), "queries": []}  # fmt: skip
    for result in results:
        entry = result.summary()
        name = file_slug(result.text)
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
    results = object_map.query(list(config.queries), config.negatives, selection=config.selection)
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


def query_entrypoint() -> None:
    run_cli(run_query, QueryConfig)


if __name__ == "__main__":
    query_entrypoint()
