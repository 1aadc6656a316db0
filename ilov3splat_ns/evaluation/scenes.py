"""Per-scene benchmark configs: the top-level `configs/<suite>/<scene>.yaml` files, what differs between scenes.

    suite: lerf-ovs                  # lerf-ovs | scannet | synthetic
    scene: figurines                 # the name in the paper's tables
    data: lerf_ovs/figurines         # scene folder, relative to --data-root
    dataparser: colmap               # ns-train dataparser subcommand
    dataparser_args: [--colmap-path, sparse/0, --images-path, images]
    labels: lerf_ovs/label/figurines # LERF-OVS label folder (relative to --data-root); null: found by the scene
    preprocess: foundation           # foundation (ilov3splat-preprocess: SAM, CLIP, DINO) | oracle (synthetic)
    method: ilov3splat               # ns-train method: ilov3splat | ilov3splat-short (the short CPU recipe)
    iterations: 30000
    min_cluster_size: 50
    selection_threshold: ...         # default: SelectionConfig's threshold (query/relevancy.py)
    exclude_classes: [wall, floor, ceiling]
    train_args: []                   # any other ns-train flags
    synthetic: {}                    # synthetic scenes only: SyntheticSceneConfig fields (seed, num_views, ...)

Every key but suite, scene and data has the default shown. `load_scene_config` rejects unknown keys and wrong
types with one line naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats.scannet import SCANNET_EXCLUDED_CLASSES
from ilov3splat_ns.query.selection import SelectionConfig

SUITES = ("lerf-ovs", "scannet", "synthetic")
DATAPARSERS = ("nerfstudio-data", "colmap", "scannet-data")
METHODS = ("ilov3splat", "ilov3splat-short")
"""The ns-train methods a scene trains with (ilov3splat_config: the method and its short CPU variant)."""
REPO_CONFIGS_DIR = Path(__file__).resolve().parents[2] / "configs"
"""configs/ of a source checkout (the benchmark's default --configs-dir)."""


class SceneConfigError(Ilov3SplatError):
    """A benchmark scene config is malformed; the message names the file and key."""


@dataclass
class SceneConfig:
    """One benchmark scene: where its data is and what it trains and evaluates with."""

    suite: str
    """lerf-ovs, scannet or synthetic."""
    scene: str
    """The scene's name in the tables (figurines, 0000_00, ...)."""
    data: str
    """Scene folder relative to --data-root."""
    dataparser: str = "nerfstudio-data"
    """ns-train dataparser subcommand: nerfstudio-data, colmap or scannet-data."""
    dataparser_args: List[str] = field(default_factory=list)
    """Extra dataparser flags; {data} is replaced by the scene folder."""
    labels: Optional[str] = None
    """LERF-OVS label folder relative to --data-root (None: SCENE/label/ or SCENE/../label/<scene>/)."""
    preprocess: str = "foundation"
    """How the semantic cache is built: foundation (ilov3splat-preprocess) or oracle (synthetic ground truth)."""
    method: str = "ilov3splat"
    """ns-train method: ilov3splat (splatfacto's 30k schedule) or ilov3splat-short (the demo's short CPU recipe)."""
    iterations: int = 30000
    """Training iterations (authors' settings: 30k)."""
    min_cluster_size: int = 50
    """Stage-1 HDBSCAN min cluster size (authors' settings 50; paper: 20-100 by scene complexity)."""
    selection_threshold: float = SelectionConfig.threshold
    """Relative threshold of the text selection."""
    exclude_classes: List[str] = field(default_factory=lambda: list(SCANNET_EXCLUDED_CLASSES))
    """ScanNet classes counted as background."""
    train_args: List[str] = field(default_factory=list)
    """Other ns-train flags (before the dataparser subcommand)."""
    synthetic: Dict[str, Any] = field(default_factory=dict)
    """Synthetic scenes: SyntheticSceneConfig fields of the generated scene."""
    path: Optional[Path] = None
    """The file it was read from."""

    @property
    def key(self) -> str:
        """suite/scene."""
        return f"{self.suite}/{self.scene}"

    def semantic_start_step(self) -> Optional[int]:
        """The --pipeline.model.semantic-start-step of train_args (None: not given, the model's default)."""
        flag = "--pipeline.model.semantic-start-step"
        for i, arg in enumerate(self.train_args):
            value = self.train_args[i + 1] if arg == flag and i + 1 < len(self.train_args) else None
            value = arg.split("=", 1)[1] if arg.startswith(flag + "=") else value
            if value is not None:
                try:
                    return int(value)
                except ValueError:
                    raise SceneConfigError(f"{self.path or self.key}: train_args {flag} {value!r}: must be an "
                                           f"integer") from None  # fmt: skip
        return None

    def as_dict(self) -> Dict[str, Any]:
        """Plain values (no path), for hashing and result files."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "path"}


_TYPES: Dict[str, Tuple[type, ...]] = {
    "suite": (str,), "scene": (str,), "data": (str,), "dataparser": (str,), "dataparser_args": (list,),
    "labels": (str, type(None)), "preprocess": (str,), "method": (str,), "iterations": (int,), "min_cluster_size": (int,),
    "selection_threshold": (float, int), "exclude_classes": (list,), "train_args": (list,), "synthetic": (dict,),
}  # fmt: skip


def load_scene_config(path: Path) -> SceneConfig:
    """Read and check one scene config (YAML)."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf8"))
    except (OSError, yaml.YAMLError) as err:
        raise SceneConfigError(f"{path}: not a readable YAML file ({type(err).__name__})") from None
    if not isinstance(data, dict):
        raise SceneConfigError(f"{path}: expected a mapping of keys (suite, scene, data, ...)")
    unknown = sorted(set(data) - set(_TYPES))
    if unknown:
        raise SceneConfigError(f"{path}: unknown key {unknown[0]!r}; known: {', '.join(_TYPES)}")
    for key in ("suite", "scene", "data"):
        if key not in data:
            raise SceneConfigError(f"{path}: missing key {key!r}")
    for key, value in data.items():
        if not isinstance(value, _TYPES[key]) or isinstance(value, bool):
            raise SceneConfigError(f"{path}: {key} must be {' or '.join(t.__name__ for t in _TYPES[key])}, "
                                   f"got {value!r}")  # fmt: skip
    for key in ("dataparser_args", "exclude_classes", "train_args"):
        if not all(isinstance(v, (str, int, float)) and not isinstance(v, bool) for v in data.get(key, [])):
            raise SceneConfigError(f"{path}: {key} must be a list of strings")
        data[key] = [str(v) for v in data.get(key, [])] if key in data else data.get(key)
    data = {k: v for k, v in data.items() if v is not None or k == "labels"}
    config = SceneConfig(**data, path=path)
    config.selection_threshold = float(config.selection_threshold)
    checks = [(config.suite in SUITES, f"suite {config.suite!r} is not one of {', '.join(SUITES)}"),
              (config.dataparser in DATAPARSERS, f"dataparser {config.dataparser!r} is not one of "
                                                 f"{', '.join(DATAPARSERS)}"),
              (config.preprocess in ("foundation", "oracle"), f"preprocess {config.preprocess!r} is not foundation "
                                                              f"or oracle"),
              (config.method in METHODS, f"method {config.method!r} is not one of {', '.join(METHODS)}"),
              (config.iterations > 0, f"iterations must be positive, got {config.iterations}"),
              (config.min_cluster_size >= 2, f"min_cluster_size must be >= 2, got {config.min_cluster_size}"),
              (0.0 <= config.selection_threshold <= 1.0, "selection_threshold must lie in [0, 1]"),
              (bool(config.scene.strip()) and "/" not in config.scene, "scene must be a non-empty name without /"),
              (not config.synthetic or config.suite == "synthetic", "synthetic settings need suite synthetic")]  # fmt: skip
    for ok, message in checks:
        if not ok:
            raise SceneConfigError(f"{path}: {message}")
    if config.synthetic:
        from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig

        known = {f.name for f in fields(SyntheticSceneConfig)}
        bad = sorted(set(config.synthetic) - known)
        if bad:
            raise SceneConfigError(f"{path}: synthetic.{bad[0]} is no SyntheticSceneConfig field")
    return config


def load_suite(suite: str, configs_dir: Optional[Path] = None) -> List[SceneConfig]:
    """Every scene config of a suite (configs/<suite>/*.yaml), sorted by file name."""
    configs_dir = Path(configs_dir) if configs_dir is not None else REPO_CONFIGS_DIR
    folder = configs_dir / suite
    files = sorted(folder.glob("*.yaml"))
    if not files:
        raise SceneConfigError(f"--configs-dir {configs_dir}: no {suite}/*.yaml scene configs; pass the configs/ "
                               f"folder of a source checkout")  # fmt: skip
    scenes = [load_scene_config(path) for path in files]
    for scene in scenes:
        if scene.suite != suite:
            raise SceneConfigError(f"{scene.path}: suite {scene.suite!r} in the {suite}/ folder")
    names = [s.scene for s in scenes]
    if len(set(names)) != len(names):
        raise SceneConfigError(f"{folder}: two configs name the same scene")
    return scenes
