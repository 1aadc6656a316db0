"""`ilov3splat-export-map`: a trained run as a self-contained object map (format: docs/object_map.md).

    ilov3splat-export-map --load-config RUN/config.yml --output-dir MAP/

Per instance of the run's saved clustering: its mean CLIP embedding at its best scale (the sweep scale at which its
Gaussians' decoded embeddings agree most), boxes in the world frame of the input data, opacity masses (the visible
one from renders of the training views), the top vocabulary labels, and its Gaussians as a PLY. Reads the run only
through `TrainedRun`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns import __version__
from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats.ground_truth import GroundTruthFileNotFoundError, load_ground_truth
from ilov3splat_ns.object_map.format import (
    EXPORT_COMMAND,
    MANIFEST_NAME,
    MAP_FORMAT,
    OBJECT_PLY_DIR,
    SCENE_PLY,
    MapManifest,
    MapObject,
    default_vocabulary_path,
    read_vocabulary,
    write_object_map,
)
from ilov3splat_ns.object_map.frames import SceneFrame
from ilov3splat_ns.object_map.geometry import object_boxes
from ilov3splat_ns.query.export import write_gaussians_ply
from ilov3splat_ns.query.relevancy import (
    CANONICAL_NEGATIVES,
    DEFAULT_TEMPERATURE,
    SelectionConfig,
    default_scales,
    lerf_relevancy,
    representative_indices,
)
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.owned_folder import claim_output_folder

DECODE_CHUNK = 1 << 18
"""Gaussians decoded at once (bounds the [chunk, D] embedding block)."""
RENDER_CHANNELS = 32
"""Objects rendered per pass when measuring visibility."""


class ExportMapError(Ilov3SplatError):
    """Bad export settings (a bad label count, no views)."""


@dataclass
class ExportMapConfig:
    """Export a trained run as an object map: objects, boxes, CLIP embeddings, labels, PLYs (docs/object_map.md)."""

    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    output_dir: Path = Path("map")
    """The map folder (created; an earlier map there is replaced; a folder of other files is refused)."""
    vocabulary: Optional[Path] = None
    """Labels to name objects with, one per line; default: the scene's instances.json categories when present, else
    the packaged household vocabulary (ilov3splat_ns/object_map/household_vocabulary.txt)."""
    top_labels: int = 5
    """Vocabulary labels kept per object, with their scores."""
    scales: Optional[Tuple[float, ...]] = None
    """Tile scales swept for each object's embedding; default: the query's 20 in [0.05, 0.5]."""
    max_views: int = 60
    """Training views rendered for the visible opacity mass (evenly spaced subset when there are more)."""
    object_plys: bool = True
    """Write objects/<id>.ply for every object (scene.ply is always written)."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings (the run's saved clustering with these settings is used)."""
    clip_pretrained: Optional[str] = None
    """A local checkpoint file (or tag) of the run's CLIP model, instead of the recorded weights (e.g. offline)."""


@dataclass
class ObjectEmbeddings:
    """Per-object embeddings at each object's best scale."""

    embeddings: Tensor
    """[K, D] unit mean embeddings."""
    scales: Tensor
    """[K] the chosen scale per object."""
    agreement: Tensor
    """[K] norm of the mean of the object's unit embeddings at its scale (over all its Gaussians)."""


@torch.no_grad()
def object_embeddings(run: TrainedRun, labels: Tensor, num_objects: int, scales: Tensor) -> ObjectEmbeddings:
    """Each object's mean embedding at the scale where its Gaussians agree most.

    The sweep runs on at most 256 Gaussians per object (`representative_indices`, as the query's sweep), scoring
    a scale by the norm of the mean of the object's unit embeddings (1 when they are all the same direction, lower
    as the object's Gaussians mix in context); ties go to the smaller scale. Each Gaussian is then decoded once,
    at its object's scale, for the mean over all of them.
    """
    device = run.device
    labels = labels.to(device).long()
    codes = run.language_codes()
    dim = run.semantics.text_encoder.dim
    reps = representative_indices(labels)
    rep_labels = labels[reps]
    rep_counts = torch.bincount(rep_labels, minlength=num_objects).clamp_min(1)[:, None]
    agreement = torch.zeros(len(scales), num_objects, device=device)
    for s, scale in enumerate(scales.tolist()):
        sums = torch.zeros(num_objects, dim, device=device)
        sums.index_add_(0, rep_labels, run.decode_language(codes[reps], float(scale)).float())
        agreement[s] = (sums / rep_counts).norm(dim=-1)
    best = torch.argmax(agreement, dim=0)  # the first maximum: ties keep the smaller scale
    sums = torch.zeros(num_objects, dim, device=device)
    object_scale = scales.to(device)[best]
    for s in torch.unique(best).tolist():
        members = torch.nonzero((labels >= 0) & (best[labels.clamp_min(0)] == s), as_tuple=False).reshape(-1)
        for start in range(0, members.numel(), DECODE_CHUNK):
            chunk = members[start : start + DECODE_CHUNK]
            sums.index_add_(0, labels[chunk], run.decode_language(codes[chunk], float(scales[s])).float())
    mean = sums / torch.bincount(labels[labels >= 0], minlength=num_objects).clamp_min(1)[:, None]
    norm = mean.norm(dim=-1)
    return ObjectEmbeddings((mean / norm.clamp_min(1e-12)[:, None]).cpu(), object_scale.cpu(), norm.cpu())


@torch.no_grad()
def visible_opacity_mass(run: TrainedRun, labels: Tensor, num_objects: int, max_views: int) -> np.ndarray:
    """[K] per object: the sum over views and pixels of its composited opacity (T·alpha of its Gaussians), divided
    by the views' total pixel count (objects rendered as one-hot channels, RENDER_CHANNELS per pass)."""
    views = run.train_views()
    if max_views < 1:
        raise ExportMapError(f"--max-views {max_views}: must be at least 1")
    if len(views) > max_views:
        views = [views[i] for i in np.linspace(0, len(views) - 1, max_views).round().astype(int)]
    labels = labels.to(run.device).long()
    mass = np.zeros(num_objects, dtype=np.float64)
    pixels = 0
    for first in range(0, num_objects, RENDER_CHANNELS):
        count = min(RENDER_CHANNELS, num_objects - first)
        inside = (labels >= first) & (labels < first + count)
        values = torch.zeros(labels.shape[0], count, device=run.device)
        values[inside, labels[inside] - first] = 1.0
        for _, camera in views:
            image, _ = run.render(camera, values)  # [H, W, count]
            mass[first : first + count] += image.double().sum(dim=(0, 1)).cpu().numpy()
            if first == 0:
                pixels += image.shape[0] * image.shape[1]
    return mass / max(pixels, 1)


def _vocabulary(run: TrainedRun, path: Optional[Path]) -> Tuple[List[str], str]:
    """(labels, where they came from): --vocabulary, else the scene's instances.json, else the packaged list."""
    if path is not None:
        return read_vocabulary(path), str(path)
    try:
        gt = load_ground_truth(run.scene_dir, require_points=False, require_instance_maps=False, check_maps=False)
        return list(gt.categories), str(run.scene_dir / "instances.json")
    except GroundTruthFileNotFoundError:
        return read_vocabulary(default_vocabulary_path()), "household_vocabulary.txt (packaged default)"


def claim_map_folder(folder: Path) -> Path:
    """The map folder, refused unless it is new, empty or an earlier map (it is replaced file by file)."""
    return claim_output_folder(folder, EXPORT_COMMAND, legacy=_holds_a_map)


def _holds_a_map(folder: Path) -> bool:
    """A map exported before folders carried an ownership marker: its manifest names the map format."""
    try:
        return json.loads((folder / MANIFEST_NAME).read_text(encoding="utf8")).get("format") == MAP_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def export_object_map(run: TrainedRun, config: ExportMapConfig) -> Dict:
    """Write the map of `run` to config.output_dir; returns a summary (counts, seconds per step)."""
    if config.top_labels < 1:
        raise ExportMapError(f"--top-labels {config.top_labels}: must be at least 1")
    timings: Dict[str, float] = {}
    start = time.perf_counter()
    out = claim_map_folder(config.output_dir)
    (out / MANIFEST_NAME).unlink(missing_ok=True)  # until the new one is written, the folder is not a map
    instances = run.clustering(config.clustering)
    labels = instances.labels.cpu().long()
    num_objects = instances.num_instances
    ids = np.arange(num_objects)
    timings["clustering_s"] = time.perf_counter() - start

    start = time.perf_counter()
    scales = default_scales() if config.scales is None else torch.tensor(config.scales, dtype=torch.float32)
    if scales.numel() == 0 or not bool(((scales > 0) & (scales <= 1)).all()):
        raise ExportMapError(f"--scales {config.scales}: need one or more tile fractions in (0, 1]")
    embedded = object_embeddings(run, labels, num_objects, scales)
    encoder = run.text_encoder(config.clip_pretrained)
    vocabulary, vocabulary_source = _vocabulary(run, config.vocabulary)
    canonical = encoder.encode_text(list(CANONICAL_NEGATIVES)).cpu()
    label_scores = lerf_relevancy(embedded.embeddings, encoder.encode_text(vocabulary).cpu(), canonical,
                                  DEFAULT_TEMPERATURE).numpy()  # [V, K]  # fmt: skip
    timings["embeddings_s"] = time.perf_counter() - start

    start = time.perf_counter()
    transform, scale = run.dataparser_transform()
    frame = SceneFrame.from_dataparser(transform, scale)
    params = frame.gaussians_to_world(run.gaussian_parameters())
    means = params["means"].double().numpy()
    boxes = object_boxes(means, labels.numpy(), ids)
    opacities = torch.sigmoid(params["opacities"]).double().numpy()
    opacity_mass = np.bincount(labels.clamp_min(0).numpy(), weights=opacities * (labels.numpy() >= 0),
                               minlength=num_objects)[:num_objects]  # fmt: skip
    timings["geometry_s"] = time.perf_counter() - start
    start = time.perf_counter()
    visible = visible_opacity_mass(run, labels, num_objects, config.max_views)
    timings["visibility_s"] = time.perf_counter() - start

    start = time.perf_counter()
    write_gaussians_ply(out / SCENE_PLY, params["means"], params["scales"], params["quats"], params["opacities"],
                        params["features_dc"], params["features_rest"])  # fmt: skip
    ply_dir = out / OBJECT_PLY_DIR
    for stale in ply_dir.glob("*.ply") if ply_dir.is_dir() else ():
        stale.unlink()  # an earlier map's objects
    objects: List[MapObject] = []
    top = min(config.top_labels, len(vocabulary))
    for k in range(num_objects):
        ply = ""
        if config.object_plys:
            ply = f"{OBJECT_PLY_DIR}/{k}.ply"
            index = labels == k
            write_gaussians_ply(out / ply, params["means"][index], params["scales"][index], params["quats"][index],
                                params["opacities"][index], params["features_dc"][index],
                                params["features_rest"][index])  # fmt: skip
        best_labels = np.argsort(-label_scores[:, k], kind="stable")[:top]
        objects.append(MapObject(
            id=k, num_gaussians=int(instances.counts[k]), centroid=boxes.centroid[k], aabb_min=boxes.aabb_min[k],
            aabb_max=boxes.aabb_max[k], obb_center=boxes.obb_center[k], obb_axes=boxes.obb_axes[k],
            obb_half_extents=boxes.obb_half_extents[k], opacity_mass=float(opacity_mass[k]),
            visible_opacity_mass=float(visible[k]), clip_scale=float(embedded.scales[k]),
            embedding_agreement=float(embedded.agreement[k]), semantic_cluster=int(instances.instance_semantic[k]),
            labels=[(vocabulary[v], float(label_scores[v, k])) for v in best_labels], ply=ply,
        ))  # fmt: skip
    checkpoint = run.checkpoint
    manifest = MapManifest(
        text_encoder=run.semantics.text_encoder, num_objects=num_objects, num_gaussians=int(labels.shape[0]),
        source={"method": "ilov3splat", "config": str(run.config_path) if run.config_path else "",
                "checkpoint": checkpoint.name if checkpoint else "", "checkpoint_source": instances.source,
                "scene": str(run.scene_dir)},
        frame=frame.to_json(),
        relevancy={"canonical_negatives": list(CANONICAL_NEGATIVES), "temperature": DEFAULT_TEMPERATURE},
        selection=SelectionConfig().manifest(), scales=[float(s) for s in scales],
        vocabulary={"source": vocabulary_source, "labels": vocabulary},
        clustering=dict(instances.parameters or asdict(config.clustering)),
        created_by=f"{EXPORT_COMMAND} (ilov3splat-ns {__version__})",
    )  # fmt: skip
    write_object_map(out, manifest, objects, embedded.embeddings.numpy(), labels.numpy())
    timings["write_s"] = time.perf_counter() - start
    return {"map": str(out), "num_objects": num_objects, "num_gaussians": int(labels.shape[0]),
            "vocabulary": vocabulary_source, "timings_s": {k: round(v, 3) for k, v in timings.items()}}  # fmt: skip


def run_export(config: ExportMapConfig) -> Dict:
    """`ilov3splat-export-map`."""
    if Path(config.load_config).is_file():
        claim_map_folder(config.output_dir)  # a folder of other files is refused before the run is loaded
    run = TrainedRun.load(config.load_config)
    summary = export_object_map(run, config)
    print(f"object map: {summary['num_objects']} objects ({summary['num_gaussians']} Gaussians) in {summary['map']}; "
          f"labels from {summary['vocabulary']}")  # fmt: skip
    return summary


def entrypoint() -> None:
    run_cli(run_export, ExportMapConfig)


if __name__ == "__main__":
    entrypoint()
