"""What a scene's labels are, whatever layout they come in: 2D selection labels and labelled 3D points.

Selection labels (3D object selection, per frame and category), first found wins:
  1. a LERF-OVS label folder (`--labels DIR`, else `SCENE/label/` or `SCENE/../label/<scene>/`): the labelled
     frames of any split, filled at the label's resolution (`formats.lerf_ovs`);
  2. the generic ground truth (`instances.json` + `instances/<stem>.png`, docs/ground_truth.md): the eval views.
Point labels (class-agnostic instance segmentation):
  1. `--gt FILE` (a gt_points.npz);
  2. ScanNet's annotation files in the scene folder (`formats.scannet`, excluded classes -> background);
  3. `SCENE/gt_points.npz`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats import lerf_ovs, scannet
from ilov3splat_ns.formats.ground_truth import GT_POINTS_FILE, INSTANCES_JSON, load_ground_truth, load_gt_points


class LabelsError(Ilov3SplatError):
    """A scene's labels cannot be read or do not fit the run."""


@dataclass
class LabelledFrame:
    """One labelled view: its image stem, the label resolution and its per-category masks (read on demand)."""

    stem: str
    """Image name without extension, matched against the run's frames."""
    height: int
    """Label resolution H: the view is rendered at this size."""
    width: int
    """Label resolution W."""
    masks: Callable[[], Dict[str, np.ndarray]]
    """() -> category -> bool [height, width] (only the categories present in the frame)."""


@dataclass
class SelectionLabels:
    """Per-frame category masks for the 3D object selection protocol."""

    source: Literal["lerf-ovs", "instance-maps"]
    """Which layout they come from."""
    location: Path
    """The label folder (LERF-OVS) or the scene folder (instance maps)."""
    categories: List[str]
    """Every category, the text queries, in first-appearance order."""
    frames: List[LabelledFrame]
    """The labelled frames."""
    split: Literal["all", "eval"]
    """Which of the run's views they label: LERF-OVS frames may be in any split, instance maps label eval views."""
    instance_counts: Optional[Dict[str, int]] = None
    """GT instances per category, where the labels know them (instance maps; LERF-OVS masks do not)."""


@dataclass
class PointLabels:
    """Labelled 3D points for the class-agnostic instance protocol."""

    source: Literal["scannet", "gt-points"]
    """Which layout they come from."""
    location: Path
    """The file (gt_points.npz) or scene folder (ScanNet) read."""
    points: np.ndarray
    """[M, 3] float32 in the scene's own world frame (before nerfstudio's dataparser transform)."""
    instance: np.ndarray
    """[M] int: > 0 instance, 0 background (evaluated, not scored), < 0 ignored."""
    excluded_classes: Tuple[str, ...] = ()
    """ScanNet classes mapped to background."""


def lerf_selection_labels(label_dir: Path, frame_stems: Sequence[str]) -> SelectionLabels:
    """LERF-OVS labels of a folder, after checking every labelled frame is one of `frame_stems`."""
    labels = lerf_ovs.load_lerf_labels(label_dir)
    stems = lerf_ovs.match_labelled_frames(labels, frame_stems)
    categories = list(dict.fromkeys(c for stem in stems for c in labels[stem].categories))
    frames = [LabelledFrame(stem, labels[stem].height, labels[stem].width, labels[stem].category_masks)
              for stem in stems]  # fmt: skip
    return SelectionLabels("lerf-ovs", Path(label_dir), categories, frames, "all")


def instance_map_selection_labels(scene_dir: Path, eval_stems: Sequence[str]) -> SelectionLabels:
    """Category masks of the eval views from the generic ground truth (every eval view needs an instance map)."""
    gt = load_ground_truth(scene_dir, require_points=False)
    categories = list(gt.categories)
    ids = {category: gt.instances_of_category(category) for category in categories}

    def reader(stem: str) -> Callable[[], Dict[str, np.ndarray]]:
        def masks() -> Dict[str, np.ndarray]:
            instance_map = gt.instance_map(stem)
            out = {category: np.isin(instance_map, ids[category]) for category in categories}
            return {category: mask for category, mask in out.items() if mask.any()}  # visible categories only

        return masks

    frames = []
    for stem in eval_stems:
        height, width = gt.instance_map(stem).shape
        frames.append(LabelledFrame(stem, height, width, reader(stem)))
    counts = {category: len(ids[category]) for category in categories}
    return SelectionLabels("instance-maps", Path(scene_dir), categories, frames, "eval", counts)


def find_selection_labels(
    scene_dir: Path, all_stems: Sequence[str], eval_stems: Sequence[str], label_dir: Optional[Path] = None
) -> Optional[SelectionLabels]:
    """The scene's selection labels (module docstring for the order), or None when it carries none."""
    if label_dir is not None:
        return lerf_selection_labels(label_dir, all_stems)
    found = lerf_ovs.find_label_dir(scene_dir)
    if found is not None:
        return lerf_selection_labels(found, all_stems)
    if (Path(scene_dir) / INSTANCES_JSON).is_file():
        return instance_map_selection_labels(scene_dir, eval_stems)
    return None


def read_gt_points(path: Path, scene_dir: Optional[Path] = None) -> PointLabels:
    """A gt_points.npz (docs/ground_truth.md), validated against the instances.json beside it or in the scene (an
    id it does not list would be scored as an extra instance)."""
    path = Path(path)
    if not path.is_file():
        raise LabelsError(f"--gt {path}: no such file; pass a gt_points.npz (docs/ground_truth.md)")
    listing = [p / INSTANCES_JSON for p in (path.parent, scene_dir) if p is not None and (p / INSTANCES_JSON).is_file()]
    if listing:
        points, instance = load_gt_points(path, listing[0])
        return PointLabels("gt-points", path, points, instance)
    try:
        with np.load(path, allow_pickle=False) as gt:
            points, instance = gt["points"], gt["instance"]
    except (OSError, ValueError, KeyError) as err:
        raise LabelsError(f"--gt {path}: not a gt_points.npz with 'points' and 'instance' ({err})") from None
    return PointLabels("gt-points", path, points, instance)


def find_point_labels(
    scene_dir: Path,
    gt_points: Optional[Path] = None,
    exclude_classes: Sequence[str] = scannet.SCANNET_EXCLUDED_CLASSES,
) -> Optional[PointLabels]:
    """The scene's labelled points (module docstring for the order), or None when it carries none."""
    if gt_points is not None:
        return read_gt_points(gt_points, Path(scene_dir))
    scene_dir = Path(scene_dir)
    if scannet.has_annotations(scene_dir):
        annotations = scannet.load_scannet_annotations(scene_dir, exclude_classes)
        return PointLabels("scannet", scene_dir, annotations.points, annotations.instance, annotations.excluded)
    if (scene_dir / GT_POINTS_FILE).is_file():
        return read_gt_points(scene_dir / GT_POINTS_FILE, scene_dir)
    return None
