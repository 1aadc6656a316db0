"""`ilov3splat-edit`: remove objects from a trained scene, or keep only some, by name; save the edited scene.

    ilov3splat-edit --load-config RUN/config.yml --remove "red ball" --output-dir edits/no_ball
    ilov3splat-edit --load-config RUN/config.yml --keep "table" --render-views eval

Writes a 3DGS PLY of the edited scene (ns-export's layout) and a nerfstudio run of it that ns-viewer, ns-render,
ns-eval and ilov3splat-query open (`scene_edit.write_edited_scene`). Objects are selected as `ilov3splat-query`
selects them (the same --threshold, --threshold-mode, --min-score, --score-level). Bad input (a query without match,
removing everything, an existing output folder) prints `error: <one line>`, exits 2 and writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Optional, Tuple

import tyro

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.editing.scene_edit import EditedScene, EditError, check_new_folder, plan_edit, write_edited_scene
from ilov3splat_ns.query.selection import SelectionConfig
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.io import file_slug


@dataclass
class EditConfig:
    """Remove objects from a trained scene (or keep only some) by name; write the edited scene as a 3DGS PLY and
    as a nerfstudio run."""

    load_config: Path = Path("config.yml")
    """The run's config.yml."""
    remove: Tuple[str, ...] = ()
    """Text queries of the objects to remove, e.g. "red ball" (every instance the query selects)."""
    keep: Tuple[str, ...] = ()
    """Text queries of the objects to keep: everything else is removed (with --remove: minus those)."""
    negatives: Tuple[str, ...] = ()
    """Negative prompts: clusters closer to one of these than to the query are not selected."""
    selection: Annotated[SelectionConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=SelectionConfig)
    """Which clusters a query selects: --threshold, --threshold-mode, --min-score, --score-level (as ilov3splat-query)."""
    drop_floaters: bool = True
    """Also drop the unclustered (noise) Gaussians inside a removed object's box (its fringe)."""
    output_dir: Optional[Path] = None
    """A new folder for the edited scene; default RUN/edits/<what was edited>. Never overwritten."""
    render_views: Literal["none", "eval"] = "none"
    """eval: also write renders/<view>.png, the eval views before | after the edit."""
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    """Two-stage clustering settings (the run's saved clustering with these settings)."""


def default_output_dir(config: EditConfig) -> Path:
    """RUN/edits/remove_red_ball[_keep_table]."""
    parts = [f"remove_{file_slug(t)}" for t in config.remove] + [f"keep_{file_slug(t)}" for t in config.keep]
    return config.load_config.parent / "edits" / ("_".join(parts)[:80] or "edit")


def run_edit(config: EditConfig) -> EditedScene:
    """`ilov3splat-edit`; returns what it wrote."""
    if not config.remove and not config.keep:
        raise EditError('nothing to edit: pass --remove TEXT (e.g. --remove "red ball") and/or --keep TEXT')
    config.selection.check(EditError)
    out = check_new_folder(config.output_dir or default_output_dir(config))  # before loading and clustering
    run = TrainedRun.load(config.load_config)
    plan = plan_edit(run, config.remove, config.keep, config.negatives, config.selection, config.clustering,
                     config.drop_floaters)  # fmt: skip
    for verb, entries in (("removed", plan.queries["remove"]), ("kept", plan.queries["keep"])):
        for entry in entries:
            found = ", ".join(f"#{i['id']} ({i['num_gaussians']} Gaussians, score {i['score']:.3f})"
                              for i in entry["instances"])  # fmt: skip
            print(f"{verb} {entry['query']!r}: {len(entry['instances'])} instance(s): {found}")
    if plan.floaters.any():
        print(f"dropped {int(plan.floaters.sum())} floaters (noise Gaussians inside the removed objects' boxes)")
    scene = write_edited_scene(run, plan, out, config.render_views)
    print(f"{scene.num_gaussians} of {run.num_gaussians} Gaussians remain")
    print(f"Edited scene (3DGS PLY, {scene.ply_gaussians} Gaussians): {scene.ply}")
    print(f"Edited run: {scene.config} (ns-viewer --load-config {scene.config})")
    for path in scene.renders:
        print(f"Before | after: {path}")
    return scene


def edit_entrypoint() -> None:
    run_cli(run_edit, EditConfig)


if __name__ == "__main__":
    edit_entrypoint()
