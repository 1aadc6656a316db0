"""Text queries on a trained run: LERF relevancy per Gaussian at the best scale, kept instances, rendered masks.

    run = TrainedRun.load(Path("outputs/.../config.yml"))
    result = answer_queries(run, ["red ball"])[0]        # QueryResult: instances, scale, Gaussian mask
    masks = render_selection(run, result.selection.mask)   # per eval camera, bool [H, W]

Reads the run only through `TrainedRun` (its text encoder, saved clustering, codes and renders). The console
scripts (`ilov3splat_ns.query_cli`, `ilov3splat_ns.evaluation.cli`) and the viewer are thin wrappers around this.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Dict, List, Literal, Optional, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.encoders.base import TextEncoder
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.query.relevancy import (
    CANONICAL_NEGATIVES,
    Selection,
    SelectionConfig,
    best_scale_relevancy,
    cluster_mean_relevancy,
    lerf_relevancy,
    representative_indices,
    select_instances,
)
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.io import atomic_write_text
from ilov3splat_ns.utils.progress import track


class LanguageSource(Protocol):
    """What a query reads of a run: per-Gaussian language codes and the decoder to CLIP space."""

    def language_codes(self, indices: Optional[Tensor] = None) -> Tensor: ...

    def decode_language(self, codes: Tensor, scale: float) -> Tensor: ...


class QueryError(Ilov3SplatError):
    """Bad input to a query (empty text, a bad threshold)."""


@dataclass
class TextEncoderOptions:
    """The text encoder: by default the one the run's semantic cache recorded (nothing to choose)."""

    kind: str = "auto"
    """auto: the run's own encoder; a kind (clip, oracle, ...) only asserts which kind it must be."""
    clip_model: Optional[str] = None
    """Only asserts the run's open_clip model (the run records it)."""
    clip_pretrained: Optional[str] = None
    """A local checkpoint file (or tag) of the run's CLIP model, used instead of the recorded weights (e.g. offline)."""


def run_text_encoder(run: TrainedRun, options: TextEncoderOptions) -> TextEncoder:
    """The run's recorded text encoder; `options` may only confirm it (or point at local weights)."""
    spec = run.semantics.text_encoder
    if options.kind != "auto" and options.kind != spec.kind:
        raise QueryError(f"--text.kind {options.kind}: the run was trained with {spec.describe()}; drop the flag")
    if options.clip_model is not None and options.clip_model != spec.model:
        raise QueryError(f"--text.clip-model {options.clip_model}: the run was trained with {spec.describe()}; drop "
                         f"the flag")  # fmt: skip
    return run.text_encoder(options.clip_pretrained)


@dataclass
class QueryResult:
    """One text query's answer."""

    text: str
    """The query."""
    scale: float
    """Tile scale chosen by the sweep."""
    selection: Selection
    """Kept instances and per-cluster scores."""
    relevancy: Optional[Tensor] = None
    """[N] LERF relevancy of every Gaussian at the chosen scale (what the viewer's heat map shows)."""

    def summary(self) -> Dict:
        """JSON-serialisable description."""
        return {
            "query": self.text,
            "scale": round(self.scale, 4),
            "matched": not self.selection.is_empty,
            "instances": [
                {
                    "id": inst.id,
                    "score": round(float(inst.score), 4),
                    "num_gaussians": int(inst.gaussian_indices.numel()),
                    "centroid": [round(float(v), 4) for v in inst.centroid] if inst.centroid is not None else None,
                    "bbox": inst.bbox.tolist() if inst.bbox is not None else None,
                }
                for inst in self.selection.instances
            ],
        }


def empty_selection(num_gaussians: int) -> Selection:
    """The answer when the clustering found no instance: nothing kept, nothing scored."""
    none = torch.zeros(0, dtype=torch.bool)
    return Selection(instances=[], mask=torch.zeros(num_gaussians, dtype=torch.bool),
                     cluster_ids=torch.zeros(0, dtype=torch.long), cluster_scores=torch.zeros(0), kept=none,
                     dropped_by_negative=none)  # fmt: skip


@torch.no_grad()
def answer_queries(
    run: TrainedRun,
    texts: Sequence[str],
    text_encoder: Optional[TextEncoder] = None,
    negatives: Sequence[str] = (),
    selection: Optional[SelectionConfig] = None,
    scales: Optional[Sequence[float]] = None,
    clustering: Optional[ClusteringConfig] = None,
    decode: Literal["representatives", "all"] = "representatives",
) -> List[QueryResult]:
    """Answer text queries: LERF relevancy of every Gaussian at the best scale, kept instances (docs/method.md §6).

    Args:
        run: the trained run.
        texts: the queries.
        text_encoder: default: the run's own (the one its semantic cache recorded).
        negatives: prompts whose better-matching clusters are dropped.
        selection: threshold, its mode, the score floor and the level clusters are scored at; default
            `SelectionConfig()` (the defaults of `ilov3splat-query`).
        scales: tile scales of the sweep; default 20 in [0.05, 0.5].
        clustering: clustering settings (the run's saved clustering with these settings is used).
        decode: "representatives" decodes only up to 256 Gaussians per cluster (`representative_indices`; at
            score_level "semantic" also 256 per stage-1 cluster) and scores clusters by their mean relevancy there:
            no per-Gaussian decode, so a query costs about the same at 100k or 3M Gaussians. "all"
            decodes every Gaussian once per chosen scale (exact cluster means; clusters of ≤ 256 Gaussians score
            the same either way).
    """
    texts = [t.strip() for t in texts]
    if not texts or any(not t for t in texts):
        raise QueryError('empty query text: pass one or more non-empty strings, e.g. "red toy chair"')
    selection = (selection or SelectionConfig()).check(QueryError)
    encoder = text_encoder if text_encoder is not None else run.text_encoder()
    device = run.device
    instances = run.clustering(clustering)
    if instances.num_instances == 0:
        # Nothing to score: every query is answered "no instances" (the CLI says so and exits 0).
        return [QueryResult(text, 0.0, empty_selection(run.num_gaussians)) for text in texts]
    labels = instances.labels.to(device)
    positives = encoder.encode_text(texts).to(device)
    canonical = encoder.encode_text(list(CANONICAL_NEGATIVES)).to(device)
    prompts = encoder.encode_text(list(negatives)).to(device) if negatives else None
    if decode == "representatives":
        semantic = instances.semantic_labels.to(device) if selection.score_level == "semantic" else None
        return answer_on_representatives(run, texts, instances, labels, semantic, positives, canonical, prompts,
                                          selection, scales)  # fmt: skip
    codes = run.language_codes()

    # The sweep scores scales by cluster means, which a few hundred Gaussians per cluster estimate well: the
    # decoder runs once per scale on those, then once over every Gaussian at each query's chosen scale.
    reps = representative_indices(labels)
    sweep = best_scale_relevancy(
        lambda scale: run.decode_language(codes[reps], float(scale)), scales, positives, canonical, labels[reps]
    )
    # The full decode is the costly step: once per distinct chosen scale, scoring every query at that scale and
    # the negative prompts in one relevancy call.
    best_scales = sweep.best_scale.tolist()
    relevancy: List[Tensor] = [None] * len(texts)  # type: ignore[list-item]
    negative_relevancy: List[Tensor] = [None] * len(texts)  # type: ignore[list-item]
    for scale in sorted(set(best_scales)):
        at_scale = [q for q, s in enumerate(best_scales) if s == scale]
        embeddings = run.decode_language(codes, float(scale))
        rows = positives[at_scale] if prompts is None else torch.cat([positives[at_scale], prompts])
        scored = lerf_relevancy(embeddings, rows, canonical)  # [len(at_scale) (+ prompts), N]
        for i, q in enumerate(at_scale):
            relevancy[q] = scored[i]
            negative_relevancy[q] = scored[len(at_scale) :]
    boxes = (instances.centroids.to(device), instances.bbox_min.to(device), instances.bbox_max.to(device))
    selections = select_instances(
        torch.stack(relevancy), labels, threshold=selection.threshold, mode=selection.threshold_mode,
        negative_relevancy=torch.stack(negative_relevancy) if prompts is not None else None,
        semantic_labels=instances.semantic_labels.to(device) if selection.score_level == "semantic" else None,
        min_score=selection.min_score, instance_boxes=boxes,
    )  # fmt: skip
    return [QueryResult(text, float(sweep.best_scale[i]), selections[i], relevancy[i]) for i, text in enumerate(texts)]


def answer_on_representatives(
    run: "LanguageSource",
    texts,
    instances,
    labels,
    semantic,
    positives,
    canonical,
    prompts,
    selection: SelectionConfig,
    scales,
) -> List[QueryResult]:
    """`answer_queries` with decode="representatives": the sweep, negatives and selection on representatives,
    then the kept instances expanded to all their Gaussians by label (no decode over all Gaussians).

    `run` is anything with `language_codes(indices)` and `decode_language(codes, scale)` (a `TrainedRun`, or the
    model's language field and decoder in `benchmarks/clustering_speed.py`); the other arguments are
    `answer_queries`'s, its text embeddings already encoded (`semantic`: the stage-1 labels when `selection` scores
    at that level, else None)."""
    device = labels.device
    reps = representative_indices(labels)  # the sweep's, as with decode="all"
    rep_codes = run.language_codes(reps)
    sweep = best_scale_relevancy(
        lambda scale: run.decode_language(rep_codes, float(scale)), scales, positives, canonical, labels[reps],
        negative_prompts=prompts,
    )  # fmt: skip
    boxes = (instances.centroids.to(device), instances.bbox_min.to(device), instances.bbox_max.to(device))
    select = dict(threshold=selection.threshold, mode=selection.threshold_mode, min_score=selection.min_score,
                  instance_boxes=boxes)  # fmt: skip
    if semantic is None:
        selections = select_instances(sweep.relevancy, labels[reps], negative_relevancy=sweep.negative_relevancy,
                                      **select)  # fmt: skip
    else:
        # Stage-1 clusters are scored on their own representatives (their mean weighs instances by size, as over
        # all Gaussians), plus one Gaussian of every instance so that each instance of a kept cluster is returned.
        group_reps = torch.unique(torch.cat([representative_indices(semantic), representative_indices(labels, 1)]))
        group_codes = run.language_codes(group_reps)
        relevancy = torch.empty(len(texts), group_reps.shape[0], device=device)
        negative = None if prompts is None else torch.empty(len(texts), prompts.shape[0], group_reps.shape[0],
                                                            device=device)  # fmt: skip
        best_scales = sweep.best_scale.tolist()
        for scale in sorted(set(best_scales)):
            at_scale = [q for q, s in enumerate(best_scales) if s == scale]
            embeddings = run.decode_language(group_codes, float(scale))
            relevancy[at_scale] = lerf_relevancy(embeddings, positives[at_scale], canonical)
            if negative is not None:
                negative[at_scale] = lerf_relevancy(embeddings, prompts, canonical)[None]
        selections = select_instances(relevancy, labels[group_reps], negative_relevancy=negative,
                                      semantic_labels=semantic[group_reps], **select)  # fmt: skip
        # Each instance's own score (it orders the answer) from the sweep's per-instance representatives.
        instance_ids, instance_means = cluster_mean_relevancy(sweep.relevancy, labels[reps])
        for q, selection in enumerate(selections):
            for inst in selection.instances:
                inst.score = float(instance_means[q, int(torch.searchsorted(instance_ids, inst.id))])
            selection.instances.sort(key=lambda inst: -inst.score)
    # Members of every instance, ascending, from one sort of the labels (noise -1 sorts first).
    order = torch.argsort(labels, stable=True)
    num_instances = int(labels.max()) + 1 if labels.numel() else 0
    counts = torch.bincount(labels[labels >= 0], minlength=num_instances).tolist()
    starts = (int((labels < 0).sum()) + torch.cumsum(torch.tensor([0] + counts[:-1]), 0)).tolist()
    results = []
    for i, (text, selection) in enumerate(zip(texts, selections)):
        mask = torch.zeros(labels.shape[0], dtype=torch.bool, device=device)
        kept = []
        for inst in selection.instances:
            indices = order[starts[inst.id] : starts[inst.id] + counts[inst.id]]
            mask[indices] = True
            kept.append(replace(inst, gaussian_indices=indices))
        results.append(QueryResult(text, float(sweep.best_scale[i]), replace(selection, instances=kept, mask=mask)))
    return results


@torch.no_grad()
def gaussian_relevancy(run: TrainedRun, text: str, scale: float, text_encoder: Optional[TextEncoder] = None) -> Tensor:
    """[N] LERF relevancy of every Gaussian to `text` at `scale`: one full decode (the viewer's heat map; queries
    decoded on cluster representatives do not compute it)."""
    encoder = text_encoder if text_encoder is not None else run.text_encoder()
    positive = encoder.encode_text([text]).to(run.device)
    canonical = encoder.encode_text(list(CANONICAL_NEGATIVES)).to(run.device)
    return lerf_relevancy(run.decode_language(run.language_codes(), float(scale)), positive, canonical)[0]


@torch.no_grad()
def render_selection(run: TrainedRun, gaussian_mask: Tensor, threshold: float = 0.5) -> Dict[str, np.ndarray]:
    """Per eval view, bool [H, W]: pixels where the selected Gaussians make up at least `threshold` of the
    accumulated opacity (the rendered silhouette of the selection). A [N, Q] mask renders Q selections in one pass
    per view and gives [H, W, Q]."""
    values = gaussian_mask.to(run.device).float()
    channels = values if values.ndim == 2 else values[:, None]
    out = {}
    for stem, camera in track(run.eval_views(), "Rendering selection masks of the eval views"):
        silhouette = (run.render(camera, channels)[0] >= threshold).cpu().numpy()
        out[stem] = silhouette if values.ndim == 2 else silhouette[..., 0]
    return out


@torch.no_grad()
def render_instances(run: TrainedRun, labels: np.ndarray) -> Dict[str, np.ndarray]:
    """Per eval view, uint8 [H, W, 3]: Gaussians coloured by instance label (noise grey)."""
    from ilov3splat_ns.query.export import instance_colors

    colors = torch.as_tensor(np.asarray(instance_colors(labels)), dtype=torch.float32)
    out = {}
    for stem, camera in track(run.eval_views(), "Rendering instances in the eval views"):
        render, _ = run.render(camera, colors)
        out[stem] = (render.clamp(0, 1) * 255).round().byte().cpu().numpy()
    return out


def write_selection_ply(run: TrainedRun, path: Path, gaussian_mask: Tensor, like_ns_export: bool = False) -> int:
    """The selected Gaussians as a standard 3DGS PLY (`run.splat_parameters`: what ns-export writes); returns how
    many. `like_ns_export`: also leave out, as `ns-export gaussian-splat` does, Gaussians with NaN/Inf parameters or
    an opacity below 1/255 (which rasterizers skip), so the file equals ns-export's of the same Gaussians."""
    from ilov3splat_ns.query.export import ns_export_rows, write_gaussians_ply

    p = run.splat_parameters(gaussian_mask)
    if like_ns_export:
        rows = torch.from_numpy(ns_export_rows(p))
        p = {name: value[rows] if value is not None else None for name, value in p.items()}
    return write_gaussians_ply(path, p["means"], p["scales"], p["quats"], p["opacities"], p["sh_dc"], p["sh_rest"])


def write_json(path: Path, data: Dict) -> None:
    """Atomic, indented JSON."""
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")
