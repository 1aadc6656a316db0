"""Querying an exported object map alone: numpy and the text encoder the map records; no checkpoint, no nerfstudio.

    from ilov3splat_ns.object_map import ObjectMap

    scene = ObjectMap.load("MAP/")
    for match in scene.query("red mug").matches:
        print(match.object.id, match.score, match.object.centroid, match.object.obb_half_extents)

A query scores every object by the LERF relevancy of its mean embedding against the canonical negatives recorded in
the map, then keeps objects the way the full query (`ilov3splat_ns.query.scene_query.answer_queries`) keeps
instances: negatives drop objects closer to them, objects under min_score never match, the rest pass a relative
(x the best) or absolute threshold. Both scoring steps are `ilov3splat_ns.query.relevancy`'s (torch on the CPU; that
module imports no model code).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Sequence, Union, overload

import numpy as np
import torch

from ilov3splat_ns.encoders.base import TextEncoder
from ilov3splat_ns.encoders.registry import build_text_encoder
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.object_map.format import (
    SCENE_PLY,
    MapManifest,
    MapObject,
    read_gaussian_labels,
    read_manifest,
    read_objects,
)
from ilov3splat_ns.query.relevancy import cluster_mean_relevancy, keep_clusters, lerf_relevancy
from ilov3splat_ns.query.selection import SelectionConfig

_SELECTION_FIELDS = {f.name for f in fields(SelectionConfig)}


class MapQueryError(Ilov3SplatError):
    """Bad input to a map query (empty text, a bad threshold)."""


@dataclass
class MapMatch:
    """One object answering a query."""

    object: MapObject
    """The object (boxes, labels, PLY)."""
    score: float
    """LERF relevancy of its embedding to the query."""

    def summary(self) -> Dict[str, Any]:
        entry = self.object.to_json()
        return {"id": entry.pop("id"), "score": round(self.score, 4), **entry}


@dataclass
class MapQueryResult:
    """One text query's answer from the map."""

    text: str
    """The query."""
    matches: List[MapMatch]
    """Kept objects, highest score first; empty when nothing matched."""
    scores: np.ndarray
    """[K] relevancy of every object (map order)."""
    dropped_by_negative: np.ndarray
    """[K] bool, objects removed because a negative prompt matched them better."""

    @property
    def ids(self) -> List[int]:
        """Ids of the kept objects, best first."""
        return [m.object.id for m in self.matches]

    @property
    def is_empty(self) -> bool:
        return not self.matches

    def summary(self) -> Dict[str, Any]:
        return {"query": self.text, "matched": bool(self.matches), "instances": [m.summary() for m in self.matches]}


def _unit(rows: np.ndarray) -> np.ndarray:
    rows = np.asarray(rows, dtype=np.float32)
    return rows / np.maximum(np.linalg.norm(rows, axis=-1, keepdims=True), 1e-12)


class ObjectMap:
    """An exported object map (docs/object_map.md) in memory: objects, unit embeddings [K, D], and its encoder.

    Args:
        folder: the map folder.
        manifest: its manifest.
        objects: K objects.
        embeddings: [K, D] embeddings (normalised here).
        text_encoder: the encoder for queries; default: built from the manifest's spec on first use.
    """

    def __init__(self, folder: Path, manifest: MapManifest, objects: List[MapObject], embeddings: np.ndarray,
                 text_encoder: Optional[TextEncoder] = None) -> None:  # fmt: skip
        self.folder = Path(folder)
        self.manifest = manifest
        self.objects = objects
        self.embeddings = _unit(embeddings)
        self._text_encoder = text_encoder
        self._gaussian_labels: Optional[np.ndarray] = None
        self._canonical: Optional[np.ndarray] = None
        self._text_cache: Dict[str, np.ndarray] = {}
        self._by_id = {o.id: i for i, o in enumerate(objects)}
        self._semantic = np.array([o.semantic_cluster for o in objects], dtype=np.int64)
        self._counts = np.array([o.num_gaussians for o in objects], dtype=np.float64)

    @classmethod
    def load(cls, folder: Union[str, Path], text_encoder: Optional[TextEncoder] = None) -> "ObjectMap":
        """Read a map folder (manifest, objects.json, embeddings; the Gaussian labels when first asked for)."""
        folder = Path(folder)
        manifest = read_manifest(folder)
        objects, embeddings = read_objects(folder, manifest)
        return cls(folder, manifest, objects, embeddings, text_encoder)

    # ---------------------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.objects)

    def object(self, object_id: int) -> MapObject:
        """The object with this id."""
        if object_id not in self._by_id:
            raise MapQueryError(f"object {object_id}: not in {self.folder} (ids: {sorted(self._by_id)[:20]})")
        return self.objects[self._by_id[object_id]]

    @property
    def gaussian_labels(self) -> np.ndarray:
        """[N] int32 object id per Gaussian (= vertex of scene.ply), -1 = noise."""
        if self._gaussian_labels is None:
            self._gaussian_labels = read_gaussian_labels(self.folder, self.manifest)
        return self._gaussian_labels

    @property
    def scene_ply(self) -> Path:
        return self.folder / SCENE_PLY

    def text_encoder(self, weights: Optional[str] = None) -> TextEncoder:
        """The encoder the map's embeddings live with (built from the manifest's spec, on the CPU, once)."""
        if self._text_encoder is None or weights is not None:
            self._text_encoder = build_text_encoder(self.manifest.text_encoder, "cpu", weights)
        return self._text_encoder

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """[Q, D] unit float32 embeddings of texts (each string encoded once per map, then remembered)."""
        missing = [t for t in dict.fromkeys(texts) if t not in self._text_cache]
        if missing:
            encoded = self.text_encoder().encode_text(missing)
            encoded = encoded.detach().cpu().numpy() if hasattr(encoded, "detach") else np.asarray(encoded)
            self._text_cache.update(zip(missing, _unit(encoded)))
        dim = self.manifest.text_encoder.dim
        return np.stack([self._text_cache[t] for t in texts]) if texts else np.zeros((0, dim), np.float32)

    def canonical_negatives(self) -> np.ndarray:
        """[M, D] the recorded canonical negatives, encoded."""
        if self._canonical is None:
            self._canonical = self.encode(list(self.manifest.relevancy["canonical_negatives"]))
        return self._canonical

    def relevancy(self, embeddings: np.ndarray) -> np.ndarray:
        """[Q, K] LERF relevancy of every object to query embeddings [Q, D]."""
        temperature = float(self.manifest.relevancy["temperature"])
        scores = lerf_relevancy(torch.from_numpy(self.embeddings), torch.from_numpy(_unit(embeddings)),
                                torch.from_numpy(self.canonical_negatives()), temperature)  # fmt: skip
        return scores.numpy()

    # ---------------------------------------------------------------------------------------------------------

    @overload
    def query(self, texts: str, negatives: Sequence[str] = ..., threshold: Optional[float] = ...,
              threshold_mode: Optional[str] = ..., min_score: Optional[float] = ...,
              score_level: Optional[str] = ..., selection: Optional[SelectionConfig] = ...) -> MapQueryResult: ...  # fmt: skip

    @overload
    def query(self, texts: Sequence[str], negatives: Sequence[str] = ..., threshold: Optional[float] = ...,
              threshold_mode: Optional[str] = ..., min_score: Optional[float] = ...,
              score_level: Optional[str] = ...,
              selection: Optional[SelectionConfig] = ...) -> List[MapQueryResult]: ...  # fmt: skip

    def query(
        self,
        texts: Union[str, Sequence[str]],
        negatives: Sequence[str] = (),
        threshold: Optional[float] = None,
        threshold_mode: Optional[Literal["relative", "absolute"]] = None,
        min_score: Optional[float] = None,
        score_level: Optional[Literal["instance", "semantic"]] = None,
        selection: Optional[SelectionConfig] = None,
    ):
        """Objects answering each text (one result for a string, a list for a sequence).

        Args:
            texts: the queries.
            negatives: prompts whose better-matching objects are dropped.
            threshold: kept objects score >= threshold x the best ("relative") or >= threshold ("absolute");
                default: the map's recorded default (the full query's `SelectionConfig`).
            threshold_mode: how threshold is read; default: the map's.
            min_score: objects below this relevancy never match; default: the map's.
            score_level: score objects, or their stage-1 clusters (Gaussian-weighted) returning every object of
                a kept cluster, as the full query's --score-level; default "instance".
            selection: all four at once (`ilov3splat-query --map`); the arguments above, when given, override it.
        """
        single = isinstance(texts, str)
        queries = [t.strip() for t in ([texts] if single else list(texts))]
        if not queries or any(not t for t in queries):
            raise MapQueryError('empty query text: pass one or more non-empty strings, e.g. "red mug"')
        if selection is None:  # the map's recorded defaults (maps written before min_score was recorded: 0)
            recorded = {k: v for k, v in self.manifest.selection.items() if k in _SELECTION_FIELDS}
            selection = SelectionConfig(**{"min_score": 0.0, **recorded})
        given = {"threshold": threshold, "threshold_mode": threshold_mode, "min_score": min_score,
                 "score_level": score_level}  # fmt: skip
        selection = replace(selection, **{k: v for k, v in given.items() if v is not None}).check(MapQueryError)
        threshold, mode, min_score = float(selection.threshold), selection.threshold_mode, float(selection.min_score)
        score_level = selection.score_level
        prompts = [p.strip() for p in negatives if p.strip()]
        scores = self.relevancy(self.encode(queries))  # [Q, K]
        negative_scores = self.relevancy(self.encode(prompts)) if prompts else None  # [P, K]
        results = [self._select(text, scores[q], negative_scores, threshold, mode, min_score, score_level)
                   for q, text in enumerate(queries)]  # fmt: skip
        return results[0] if single else results

    def _select(self, text: str, scores: np.ndarray, negative_scores: Optional[np.ndarray], threshold: float,
                mode: str, min_score: float, score_level: str) -> MapQueryResult:  # fmt: skip
        """`select_instances` on per-object scores [K] (and negative prompts' [P, K])."""
        rows = torch.from_numpy(np.asarray(scores, dtype=np.float32))[None]  # [1, K]
        negatives = None if negative_scores is None else torch.from_numpy(np.asarray(negative_scores, np.float32))
        if score_level == "semantic" and len(self.objects):
            # A stage-1 cluster's mean relevancy over its Gaussians: its objects' scores weighted by their counts.
            groups, group_of = np.unique(self._semantic, return_inverse=True)
            index = torch.from_numpy(group_of.astype(np.int64))
            weights = torch.from_numpy(self._counts)
            _, group_scores = cluster_mean_relevancy(rows, index, weights)
            group_negatives = None if negatives is None else cluster_mean_relevancy(negatives, index, weights)[1]
        else:
            group_of = np.arange(len(self.objects))
            group_scores, group_negatives = rows, negatives
        kept_groups, dropped = keep_clusters(group_scores, None if group_negatives is None else group_negatives[None],
                                             threshold, mode, min_score)  # fmt: skip
        kept_groups, dropped = kept_groups[0].numpy(), dropped[0].numpy()
        kept = np.flatnonzero(kept_groups[group_of])
        kept = kept[np.argsort(-scores[kept], kind="stable")]
        matches = [MapMatch(self.objects[k], float(scores[k])) for k in kept]
        return MapQueryResult(text, matches, scores, dropped[group_of])
