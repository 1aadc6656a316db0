"""Editing a trained scene by name: remove or keep objects, and save the edited scene (docs/usage.md, Editing).

    run = TrainedRun.load(Path("RUN/config.yml"))
    plan = plan_edit(run, remove=["red ball"])                      # EditPlan: keep [N] bool, what matched
    scene = write_edited_scene(run, plan, Path("edits/no_ball"))    # splat.ply and a nerfstudio run of the result

An edit keeps or drops whole instances of the run's saved clustering, selected as `ilov3splat-query` selects them
(`answer_queries` with a `SelectionConfig`). Nothing is retrained: the surface an object hid from every training view
was never seen, so its removal leaves a hole there. `drop_floaters` also drops the unclustered (noise) Gaussians left
inside a removed instance's box, its fringe that the clustering did not claim.

The edited run is the source's checkpoint with only the remaining Gaussians (`TrainedRun.subset_checkpoint`), its
clustering restricted to them (`clustering.two_stage.restrict_instances`, saved under the new checkpoint's key), and a
record of how it was made (edit.json). The language field is a hash grid over positions: it stays as it is.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.clustering.saved import InstanceLabels, save_clustering
from ilov3splat_ns.clustering.two_stage import ClusteringConfig, restrict_instances
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.query.scene_query import answer_queries, write_json, write_selection_ply
from ilov3splat_ns.query.selection import SelectionConfig
from ilov3splat_ns.trained_run import TrainedRun, clustering_key
from ilov3splat_ns.utils.io import atomic_open, atomic_write_text, check_output_dir
from ilov3splat_ns.utils.owned_folder import OWNER_FILE
from ilov3splat_ns.utils.progress import track

EDIT_COMMAND = "ilov3splat-edit"
EDIT_RECORD = "edit.json"
"""How an edited scene was made, in its output folder and in its run folder."""
SPLAT_PLY = "splat.ply"
"""The edited scene as a 3DGS PLY (ns-export gaussian-splat's file name)."""
FLOATER_BOX_MARGIN = 0.1
"""A removed instance's box is grown by this fraction of its size on each side when looking for floaters."""


class EditError(Ilov3SplatError):
    """An edit that cannot be made (nothing asked, a query without match, everything removed, an existing folder)."""


@dataclass
class EditPlan:
    """Which Gaussians an edit keeps, and why."""

    keep: Tensor
    """[N] bool, the Gaussians of the edited scene."""
    removed: Tensor
    """[N] bool, the Gaussians of the removed instances (before the floaters)."""
    floaters: Tensor
    """[N] bool, noise Gaussians dropped inside the removed instances' boxes."""
    queries: Dict[str, List[Dict]] = field(default_factory=dict)
    """{"remove": [...], "keep": [...]}: each query's answer (QueryResult.summary: instances, scores, counts)."""
    settings: Dict = field(default_factory=dict)
    """Negatives, selection and clustering settings, floater cleanup: what the record keeps of the request."""

    def record(self, run: TrainedRun) -> Dict:
        """The JSON record of the edit (edit.json, without the output paths)."""
        return {"written_by": EDIT_COMMAND, "source": {"config": str(run.config_path), "checkpoint": str(run.checkpoint),
                "num_gaussians": int(self.keep.shape[0])}, **self.queries, **self.settings,
                "num_removed": int(self.removed.sum()), "num_floaters": int(self.floaters.sum()),
                "num_gaussians": int(self.keep.sum())}  # fmt: skip


def check_new_folder(folder: Path, flag: str = "--output-dir") -> Path:
    """Refuse an output folder that exists with anything in it (nothing is ever overwritten); check that its parent
    is writable. Returns the folder, absolute."""
    folder = Path(folder).absolute()
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise EditError(f"{flag} {folder}: exists; choose a new folder (an edit never overwrites; nothing was "
                        f"changed)")  # fmt: skip
    check_output_dir(folder.parent)
    return folder


def floaters_in_boxes(means: Tensor, labels: Tensor, instances: InstanceLabels, removed_ids: Sequence[int],
                      margin: float = FLOATER_BOX_MARGIN) -> Tensor:  # fmt: skip
    """bool [N]: noise Gaussians (label -1) whose mean lies in the box of a removed instance, grown by `margin` of its
    size on each side. Only noise: another instance's Gaussians inside the box (the table under a ball) stay."""
    floaters = torch.zeros(labels.shape[0], dtype=torch.bool)
    noise = labels.cpu() < 0
    means = means.cpu().float()
    for instance in removed_ids:
        low, high = instances.bbox_min[instance].cpu().float(), instances.bbox_max[instance].cpu().float()
        grow = margin * (high - low)
        inside = ((means >= low - grow) & (means <= high + grow)).all(dim=1)
        floaters |= noise & inside
    return floaters


def plan_edit(
    run: TrainedRun,
    remove: Sequence[str] = (),
    keep: Sequence[str] = (),
    negatives: Sequence[str] = (),
    selection: Optional[SelectionConfig] = None,
    clustering: Optional[ClusteringConfig] = None,
    drop_floaters: bool = True,
) -> EditPlan:
    """The Gaussians left after removing the instances matching `remove` and, when `keep` is given, keeping only those
    matching `keep` (and not `remove`). Every query must match (an unknown object is an error, not a no-op)."""
    remove, keep = [t.strip() for t in remove], [t.strip() for t in keep]
    if not remove and not keep:
        raise EditError('nothing to edit: pass --remove TEXT (e.g. --remove "red ball") and/or --keep TEXT')
    for flag, texts in (("--remove", remove), ("--keep", keep)):
        if any(not t for t in texts):
            raise EditError(f'{flag}: empty query text; pass non-empty queries, e.g. {flag} "red ball"')
    selection = selection or SelectionConfig()
    clustering = clustering or ClusteringConfig()
    instances = run.clustering(clustering)
    if instances.num_instances == 0:
        raise EditError(f"{run.config_path}: the clustering found no instances, so no object can be named; train "
                        f"longer or lower --clustering.min-cluster-size")  # fmt: skip
    results = answer_queries(run, remove + keep, negatives=negatives, selection=selection, clustering=clustering)
    for flag, result in zip(["--remove"] * len(remove) + ["--keep"] * len(keep), results):
        if result.selection.is_empty:
            best = float(result.selection.cluster_scores.max()) if result.selection.cluster_scores.numel() else 0.0
            raise EditError(f"{flag} {result.text!r}: no match on {run.config_path} (best instance score "
                            f"{best:.3f}, --min-score {selection.min_score}); check the text with ilov3splat-query "
                            f"or lower --min-score (nothing was written)")  # fmt: skip
    num = run.num_gaussians
    removed = torch.zeros(num, dtype=torch.bool)
    for result in results[: len(remove)]:
        removed |= result.selection.mask.cpu()
    kept = torch.ones(num, dtype=torch.bool)
    if keep:
        kept = torch.zeros(num, dtype=torch.bool)
        for result in results[len(remove) :]:
            kept |= result.selection.mask.cpu()
    removed_ids = sorted({inst.id for result in results[: len(remove)] for inst in result.selection.instances})
    settings = {"negatives": list(negatives), "selection": asdict(selection), "clustering": asdict(clustering)}
    queries = {"remove": [r.summary() for r in results[: len(remove)]],
               "keep": [r.summary() for r in results[len(remove) :]]}  # fmt: skip
    return _finish_plan(run, kept & ~removed, removed, instances, removed_ids, drop_floaters and not keep, queries,
                        settings)  # fmt: skip


def plan_from_selection(run: TrainedRun, selected: Tensor, keep_selected: bool, clustering: ClusteringConfig,
                        drop_floaters: bool = True, request: Optional[Dict] = None) -> EditPlan:  # fmt: skip
    """The edit of a selection made elsewhere (the viewer's queries and clicks): remove the selected Gaussians
    [N] bool, or keep only them (`keep_selected`); `request` is recorded as how they were selected."""
    selected = selected.detach().cpu().bool()
    instances = run.clustering(clustering)
    labels = instances.labels.cpu()
    if keep_selected:
        removed = torch.zeros_like(selected)
        keep, removed_ids = selected.clone(), []
    else:
        removed, keep = selected.clone(), ~selected
        removed_ids = sorted(int(i) for i in torch.unique(labels[selected]) if int(i) >= 0)
    settings = {"clustering": asdict(clustering), **(request or {})}
    return _finish_plan(run, keep, removed, instances, removed_ids, drop_floaters and not keep_selected, {},
                        settings)  # fmt: skip


def _finish_plan(run, keep, removed, instances, removed_ids, drop_floaters, queries, settings) -> EditPlan:
    floaters = torch.zeros_like(keep)
    if drop_floaters and removed_ids:
        floaters = floaters_in_boxes(run.means, instances.labels, instances, removed_ids) & keep
    keep = keep & ~floaters
    if not keep.any():
        raise EditError("the edit removes every Gaussian of the scene; remove fewer objects or --keep one that is "
                        "not removed (nothing was written)")  # fmt: skip
    if bool(keep.all()):
        raise EditError("the edit removes nothing (the selection is empty); select an object first")
    settings = {**settings, "drop_floaters": bool(drop_floaters), "floater_box_margin": FLOATER_BOX_MARGIN}
    return EditPlan(keep=keep, removed=removed, floaters=floaters, queries=queries, settings=settings)


# ----------------------------------------------------------------------------------------------------------------
# Writing the edited scene


@dataclass
class EditedScene:
    """What `write_edited_scene` wrote."""

    folder: Path
    """The output folder."""
    ply: Path
    """folder/splat.ply, the edited scene in ns-export's 3DGS layout."""
    config: Path
    """The edited run's config.yml (folder/<experiment>/<method>/<timestamp>/, the layout ns-train writes)."""
    num_gaussians: int
    """Gaussians of the edited run."""
    ply_gaussians: int
    """Gaussians in the PLY (those ns-export writes: finite, opacity at least 1/255)."""
    renders: List[Path] = field(default_factory=list)
    """folder/renders/<view>.png: before | after, per eval view (when asked)."""
    record: Dict = field(default_factory=dict)
    """edit.json."""


def write_edited_scene(
    run: TrainedRun,
    plan: EditPlan,
    folder: Path,
    render_views: Literal["none", "eval"] = "none",
    command: str = EDIT_COMMAND,
) -> EditedScene:
    """Write the edited scene into a new `folder`, all or nothing (built in a hidden sibling folder, then renamed):

    folder/splat.ply                          the remaining Gaussians, as `ns-export gaussian-splat` writes them
    folder/edit.json                          the record: source run, queries, instances, settings, counts
    folder/<experiment>/<method>/<timestamp>/ the edited run: config.yml, nerfstudio_models/step-*.ckpt and
                                              its saved clustering, edit.json (ns-viewer / ns-render / ns-eval /
                                              ilov3splat-query --load-config .../config.yml)
    folder/renders/<view>.png                 before | after of each eval view (render_views="eval")
    """
    folder = check_new_folder(folder)
    config_text, parts = _edited_config(run, folder)
    stage = folder.parent / f".{folder.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    try:
        result = _write(run, plan, folder, stage, config_text, parts, render_views, command)
        if folder.exists():
            folder.rmdir()  # empty (check_new_folder)
        os.replace(stage, folder)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return result


def _write(run, plan, folder, stage, config_text, parts, render_views, command) -> EditedScene:
    keep = plan.keep
    run_dir = Path(*parts)
    record = plan.record(run)
    record["written_by"] = command
    ply_count = write_selection_ply(run, stage / SPLAT_PLY, keep, like_ns_export=True)
    # The edited run: the checkpoint with only the remaining Gaussians, under the source's step.
    state = run.subset_checkpoint(keep)
    step = int(state.get("step", 0))
    name = run.checkpoint.name if run.checkpoint is not None else f"step-{step:09d}.ckpt"
    checkpoint = stage / run_dir / "nerfstudio_models" / name
    with atomic_open(checkpoint) as f:
        torch.save(state, f)
    atomic_write_text(stage / run_dir / "config.yml", config_text)
    if run.config_path is not None and (run.config_path.parent / "dataparser_transforms.json").is_file():
        shutil.copy2(run.config_path.parent / "dataparser_transforms.json", stage / run_dir)
    # Its clustering: the source's, restricted, keyed to the new checkpoint (renaming the folder keeps name, size and
    # mtime, the checkpoint's fingerprint).
    clustering = ClusteringConfig(**plan.settings["clustering"])
    restricted = restrict_instances(run.clustering(clustering), keep, run.means.cpu()[keep])
    restricted.source, key = clustering_key(checkpoint, clustering)
    save_clustering(checkpoint.with_suffix(".instances.npz"), restricted, key)
    record.update(num_instances=restricted.num_instances, ply={"path": str(folder / SPLAT_PLY), "num_gaussians":
                  ply_count}, run={"config": str(folder / run_dir / "config.yml")})  # fmt: skip
    renders = _render_before_after(run, keep, stage, folder) if render_views == "eval" else []
    record["renders"] = [str(path) for path in renders]
    write_json(stage / run_dir / EDIT_RECORD, record)
    write_json(stage / EDIT_RECORD, record)
    atomic_write_text(stage / OWNER_FILE, json.dumps({"written_by": command}) + "\n")
    return EditedScene(folder=folder, ply=folder / SPLAT_PLY, config=folder / run_dir / "config.yml",
                       num_gaussians=int(keep.sum()), ply_gaussians=ply_count, renders=renders,
                       record=record)  # fmt: skip


def _edited_config(run: TrainedRun, folder: Path):
    """(config.yml text, (experiment, method, timestamp)) of the edited run: the source's config, saved under
    `folder` (so nerfstudio finds its checkpoints there), its data path absolute, not resuming anything."""
    import yaml

    if run.config_path is None:
        raise EditError("the run has no config.yml to build the edited run from; open it with --load-config")
    config = yaml.load(run.config_path.read_text(encoding="utf8"), Loader=yaml.Loader)
    config.output_dir = folder
    for name in ("load_dir", "load_step", "load_checkpoint", "load_config"):
        if hasattr(config, name):
            setattr(config, name, None)
    data = run.data_path
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.dataparser.data = data
    parts = (str(config.experiment_name), str(config.method_name), str(config.timestamp))
    return yaml.dump(config), parts


@torch.no_grad()
def _render_before_after(run: TrainedRun, keep: Tensor, stage: Path, folder: Path) -> List[Path]:
    """renders/<view>.png per eval view: the source render | the edited render, side by side."""
    from PIL import Image

    written = []
    for stem, camera in track(run.eval_views(), "Rendering the eval views before and after the edit"):
        before, after = run.render_rgb(camera)["rgb"], run.render_rgb(camera, keep)["rgb"]
        pair = torch.cat([before, torch.ones_like(before[:, :2]), after], dim=1)
        pixels = (pair.clamp(0, 1) * 255).round().byte().cpu().numpy()
        with atomic_open(stage / "renders" / f"{stem}.png") as f:
            Image.fromarray(np.ascontiguousarray(pixels)).save(f, format="PNG")
        written.append(folder / "renders" / f"{stem}.png")
    return written
