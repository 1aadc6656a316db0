"""Queries on a trained run: instances (cached per checkpoint), text selection, masks, PLY and JSON outputs.

    run = TrainedRun.load(Path("outputs/.../config.yml"))
    instances = run.instances()                       # two-stage clustering, cached beside the checkpoint
    result = run.query(["red ball"])[0]               # QueryResult: instances, scale, Gaussian mask
    masks = run.render_selection(result.selection.mask)   # per eval camera, bool [H, W]

The CLIs in `ilov3splat_ns.query.cli` are thin wrappers around this.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.data.caches import TextEncoder
from ilov3splat_ns.query.clustering import ClusteringConfig, cluster_instances
from ilov3splat_ns.query.relevancy import (
    CANONICAL_NEGATIVES,
    Selection,
    best_scale_relevancy,
    lerf_relevancy,
    representative_indices,
    select_instances,
)
from ilov3splat_ns.utils.io import atomic_write_bytes, atomic_write_text

INSTANCES_FORMAT_VERSION = 1


class QueryError(ValueError):
    """Bad input to a query (missing checkpoint, empty text, a run without instance features)."""


@dataclass
class QueryResult:
    """One text query's answer."""

    text: str
    """The query."""
    scale: float
    """Tile scale chosen by the sweep."""
    selection: Selection
    """Kept instances and per-cluster scores."""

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


def _checkpoint_fingerprint(path: Path) -> str:
    stat = path.stat()
    return f"{path.name}:{stat.st_size}:{int(stat.st_mtime)}"


class TrainedRun:
    """A trained `ns-train ilov3splat` run loaded for queries (model on `device`, eval mode).

    Args:
        config_path: the run's config.yml.
        pipeline: its loaded pipeline.
        checkpoint: the checkpoint file that was loaded.
    """

    def __init__(self, config_path: Path, pipeline, checkpoint: Path) -> None:
        self.config_path = config_path
        self.pipeline = pipeline
        self.model = pipeline.model
        self.checkpoint = checkpoint
        # Instance labels by cache key: the CLI clusters (or loads) once and then queries with the same labels.
        self._labels: Dict[str, np.ndarray] = {}
        if getattr(self.model, "semantic_heads", None) is None or "instance_features" not in self.model.gauss_params:
            raise QueryError(
                f"{config_path}: this run has no instance/language features (trained with --pipeline.model.semantics "
                f"False or by another method); train ilov3splat with a semantic cache first"
            )

    @classmethod
    def load(cls, config_path: Path) -> "TrainedRun":
        """Load a run from its config.yml (latest checkpoint)."""
        config_path = Path(config_path)
        if not config_path.is_file():
            raise QueryError(f"--load-config {config_path}: no such file; pass a run's config.yml")
        checkpoint_dir = config_path.parent / "nerfstudio_models"
        checkpoints = sorted(checkpoint_dir.glob("step-*.ckpt"))
        if not checkpoints:
            raise QueryError(f"{checkpoint_dir}: no checkpoint (step-*.ckpt); train the run (or let it save) first")
        os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")  # nerfstudio 1.1.5 checkpoints
        from nerfstudio.utils.eval_utils import eval_setup

        _, pipeline, checkpoint, _ = eval_setup(config_path, test_mode="test")
        return cls(config_path, pipeline, Path(checkpoint))

    @property
    def scene_dir(self) -> Path:
        data = Path(self.pipeline.datamanager.dataparser.config.data)
        return data if data.is_dir() else data.parent

    # ---------------------------------------------------------------------------------------------------------
    # Instances

    def instances_path(self) -> Path:
        """Where the clustering of this checkpoint is cached."""
        return self.checkpoint.with_suffix(".instances.npz")

    def instances(self, config: Optional[ClusteringConfig] = None, rebuild: bool = False) -> np.ndarray:
        """[N] int64 instance label per Gaussian (-1 = noise), cached beside the checkpoint.

        The cache records the checkpoint's fingerprint and the clustering config; either changing rebuilds it.
        """
        config = config or ClusteringConfig()
        key = hashlib.sha256(
            json.dumps({"checkpoint": _checkpoint_fingerprint(self.checkpoint), "config": asdict(config),
                        "version": INSTANCES_FORMAT_VERSION}, sort_keys=True, default=str).encode()
        ).hexdigest()  # fmt: skip
        if key in self._labels and not rebuild:
            return self._labels[key]
        path = self.instances_path()
        if path.exists() and not rebuild:
            try:
                with np.load(path, allow_pickle=False) as data:
                    if str(data["key"]) == key and data["labels"].shape[0] == self.model.num_points:
                        self._labels[key] = data["labels"].astype(np.int64)
                        return self._labels[key]
            except (OSError, ValueError, KeyError):
                pass  # corrupt or foreign file: rebuilt below
        params = self.model.gauss_params
        result = cluster_instances(
            params["instance_features"].detach().cpu(),
            params["means"].detach().cpu(),
            torch.sigmoid(params["opacities"].detach().cpu()).squeeze(-1),
            config,
        )
        labels = result.labels.cpu().numpy().astype(np.int64)
        buffer = io.BytesIO()
        np.savez(buffer, labels=labels, key=np.array(key))
        atomic_write_bytes(path, buffer.getvalue())
        self._labels[key] = labels
        return labels

    # ---------------------------------------------------------------------------------------------------------
    # Text queries

    @torch.no_grad()
    def language_codes(self) -> Tensor:
        """[N, code_dim] per-Gaussian language codes (the decoder is per pixel, so it also decodes them)."""
        heads = self.model.semantic_heads
        return heads.language_field(self.model.means, self.model.scene_box.aabb)

    @torch.no_grad()
    def query(
        self,
        texts: Sequence[str],
        text_encoder: TextEncoder,
        negatives: Sequence[str] = (),
        threshold: float = 0.85,
        threshold_mode: Literal["relative", "absolute"] = "relative",
        scales: Optional[Sequence[float]] = None,
        clustering: Optional[ClusteringConfig] = None,
        min_score: float = 0.55,
    ) -> List[QueryResult]:
        """Answer text queries: LERF relevancy of every Gaussian at the best scale, kept instances.

        `min_score` 0.55: a cluster must be clearly closer to the query than to the canonical negatives on average
        (relevancy 0.5 is a tie; unrelated queries score 0.5 +- 0.01), so a query about something absent returns
        nothing instead of the least bad cluster.
        """
        texts = [t.strip() for t in texts]
        if not texts or any(not t for t in texts):
            raise QueryError("empty query text: pass one or more non-empty strings, e.g. \"red toy chair\"")
        device = self.model.device
        labels = torch.from_numpy(self.instances(clustering)).to(device)
        positives = text_encoder.encode_text(texts).to(device)
        canonical = text_encoder.encode_text(list(CANONICAL_NEGATIVES)).to(device)
        prompts = text_encoder.encode_text(list(negatives)).to(device) if negatives else None
        codes = self.language_codes()
        decoder = self.model.semantic_heads.language_decoder

        # The sweep scores scales by cluster means, which a few hundred Gaussians per cluster estimate well: the
        # decoder runs once per scale on those, then once over every Gaussian at each query's chosen scale.
        reps = representative_indices(labels)
        sweep = best_scale_relevancy(
            lambda scale: decoder(codes[reps], float(scale)).embedding, scales, positives, canonical, labels[reps]
        )
        # The full decode is the costly step: once per distinct chosen scale, scoring every query at that scale and
        # the negative prompts in one relevancy call.
        best_scales = sweep.best_scale.tolist()
        relevancy: List[Tensor] = [None] * len(texts)  # type: ignore[list-item]
        negative_relevancy: List[Tensor] = [None] * len(texts)  # type: ignore[list-item]
        for scale in sorted(set(best_scales)):
            at_scale = [q for q, s in enumerate(best_scales) if s == scale]
            embeddings = decoder(codes, float(scale)).embedding
            rows = positives[at_scale] if prompts is None else torch.cat([positives[at_scale], prompts])
            scored = lerf_relevancy(embeddings, rows, canonical)  # [len(at_scale) (+ prompts), N]
            for i, q in enumerate(at_scale):
                relevancy[q] = scored[i]
                negative_relevancy[q] = scored[len(at_scale) :]
        selections = select_instances(
            torch.stack(relevancy), labels, threshold=threshold, mode=threshold_mode,
            negative_relevancy=torch.stack(negative_relevancy) if prompts is not None else None,
            positions=self.model.means, min_score=min_score,
        )  # fmt: skip
        return [QueryResult(text, float(sweep.best_scale[i]), selections[i]) for i, text in enumerate(texts)]

    # ---------------------------------------------------------------------------------------------------------
    # Rendering and export

    def eval_views(self) -> List[Tuple[str, object]]:
        """(image stem, camera) of each eval view."""
        dataset = self.pipeline.datamanager.eval_dataset
        names = [Path(f).stem for f in dataset._dataparser_outputs.image_filenames]
        return [(names[i], dataset.cameras[i : i + 1]) for i in range(len(names))]

    @torch.no_grad()
    def render_selection(self, gaussian_mask: Tensor, threshold: float = 0.5) -> Dict[str, np.ndarray]:
        """Per eval view, bool [H, W]: pixels where the selected Gaussians make up at least `threshold` of the
        accumulated opacity (the rendered silhouette of the selection). A [N, Q] mask renders Q selections in
        one pass per view and gives [H, W, Q]."""
        values = gaussian_mask.to(self.model.device).float()
        channels = values if values.ndim == 2 else values[:, None]
        out = {}
        for stem, camera in self.eval_views():
            silhouette = (self.model.render_channels(camera, channels)[0] >= threshold).cpu().numpy()
            out[stem] = silhouette if values.ndim == 2 else silhouette[..., 0]
        return out

    @torch.no_grad()
    def render_instances(self, labels: np.ndarray) -> Dict[str, np.ndarray]:
        """Per eval view, uint8 [H, W, 3]: Gaussians coloured by instance label (noise grey)."""
        from ilov3splat_ns.query.export import instance_colors

        colors = torch.as_tensor(np.asarray(instance_colors(labels)), dtype=torch.float32)
        out = {}
        for stem, camera in self.eval_views():
            render, _ = self.model.render_channels(camera, colors)
            out[stem] = (render.clamp(0, 1) * 255).round().byte().cpu().numpy()
        return out

    def write_ply(self, path: Path, gaussian_mask: Tensor) -> int:
        """Selected Gaussians as a standard 3DGS PLY; returns how many."""
        from ilov3splat_ns.query.export import write_gaussians_ply

        index = gaussian_mask.to(self.model.device)
        params = {k: v.detach()[index].cpu() for k, v in self.model.gauss_params.items()}
        return write_gaussians_ply(
            path, params["means"], params["scales"], params["quats"], params["opacities"].squeeze(-1),
            params["features_dc"], params["features_rest"],
        )  # fmt: skip

    def gaussians_in_scene_frame(self) -> np.ndarray:
        """[N, 3] Gaussian means mapped back to the scene's own world frame (undoing the dataparser transform)."""
        outputs = self.pipeline.datamanager.train_dataparser_outputs
        transform = outputs.dataparser_transform.cpu().double().numpy()  # [3, 4]
        means = self.model.means.detach().cpu().double().numpy() / float(outputs.dataparser_scale)
        return (means - transform[:, 3]) @ transform[:, :3]  # rotation is orthonormal: inverse = transpose


def write_json(path: Path, data: Dict) -> None:
    """Atomic, indented JSON."""
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")

