"""`ilov3splat-lift`: query any trained Gaussian splatting capture without retraining (docs/lifting.md).

    ilov3splat-lift --load-config outputs/scene/splatfacto/<timestamp>/config.yml     # splatfacto or ilov3splat run
    ilov3splat-lift --ply point_cloud.ply --data SCENE                                # a standard 3DGS PLY
    ilov3splat-query --load-config outputs/scene/ilov3splat/lifted/config.yml "red toy chair"

Opens the scene's semantic cache (`ilov3splat-preprocess`), builds an ilov3splat pipeline of the capture's
Gaussians with lifted language (`--pipeline.model.language-source lifted`), streams the training views through the
rasteriser once (per-Gaussian blending weight per SAM mask: `Ilov3SplatModel.blending_weight_sums`), associates the
masks of all views into instances and writes an ordinary ilov3splat run: config.yml, nerfstudio_models/step-*.ckpt
(the Gaussians with their lifted codes and instance features, the cache's record, how it was lifted), its saved
clustering and lift.json. Every consumer (ilov3splat-query, the viewer, -export-map, -eval-*, ns-eval) reads it
unchanged. Interrupted, it resumes from the views already summed (`.lift_state.npz`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Literal, Optional, Tuple

import numpy as np
import torch

from ilov3splat_ns.data.targets import DEFAULT_MASK_WEIGHT
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats.cache_layout import DEFAULT_CACHE_DIR_NAME
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.lift.accumulate import LiftAccumulator, mask_indicators, scene_basis, view_mask_pixels
from ilov3splat_ns.lift.instances import associate_masks, instance_features, instance_sizes
from ilov3splat_ns.utils.checkpoints import check_checkpoint_file, register_safe_globals
from ilov3splat_ns.utils.cli import run_cli
from ilov3splat_ns.utils.io import atomic_open, atomic_write_text
from ilov3splat_ns.utils.owned_folder import claim_output_folder
from ilov3splat_ns.utils.progress import status, track

COMMAND = "ilov3splat-lift"
STATE_FILE = ".lift_state.npz"
"""The views summed so far, in the output run folder while a lift runs (removed when it finishes)."""
GAUSSIAN_PARAMETERS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")
"""splatfacto's per-Gaussian parameters (checkpoint keys `_model.gauss_params.<name>`)."""
GAUSSIAN_METHODS = ("splatfacto", "splatfacto-big", "splatfacto-mcmc", "ilov3splat", "ilov3splat-short")


class LiftError(Ilov3SplatError):
    """A capture or dataset that cannot be lifted (no cameras, no Gaussians, a PLY without a needed property)."""


@dataclass
class LiftConfig:
    """Lift the scene's semantic cache onto the Gaussians of a trained capture, without training."""

    load_config: Optional[Path] = None
    """A trained run's config.yml: splatfacto, or ilov3splat (RGB-only or joint); its latest checkpoint is lifted."""
    ply: Optional[Path] = None
    """Instead of --load-config: a standard 3DGS PLY (x y z, scale_0..2, rot_0..3, opacity, f_dc_0..2, f_rest_*), in
    the frame of the cameras of --data."""
    data: Optional[Path] = None
    """The nerfstudio dataset (transforms.json, images, semantic cache) of --ply (with --load-config: the run's)."""
    cache_dir_name: str = DEFAULT_CACHE_DIR_NAME
    """The semantic cache's folder in the scene (`ilov3splat-preprocess`); its record gives the encoder and widths."""
    output_dir: Path = Path("outputs")
    """The lifted run is written to OUTPUT/EXPERIMENT/ilov3splat/TIMESTAMP/ (config.yml, nerfstudio_models/)."""
    experiment_name: Optional[str] = None
    """Default: the source run's experiment name, or the scene folder's name."""
    timestamp: str = "lifted"
    """Name of the lifted run's folder."""
    rank: int = 64
    """Rows of the basis the lifted CLIP embeddings are kept in (fewer where the cache's embeddings span fewer)."""
    mask_weight: float = DEFAULT_MASK_WEIGHT
    """w of the hybrid target normalize(w mask + (1 - w) tile), as the training targets (data/targets.py)."""
    assign_fraction: float = 0.5
    """A Gaussian belongs to a mask of a view when at least this fraction of its blending weight there is inside it."""
    min_iou: float = 0.5
    """Masks of two views whose Gaussians overlap at least this much (IoU) are one instance."""
    instance_dim: int = 16
    """Width of the lifted instance features."""
    seed: int = 0
    """Seed of the instance codes and the basis' sample of tiles."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the lift runs (auto: CUDA when available)."""
    save_every_s: float = 60.0
    """Seconds between saves of the views summed so far (resume point)."""


# ----------------------------------------------------------------------------------------------------------------
# Sources


@dataclass
class Source:
    """What is lifted: the Gaussians [N, ...] (splatfacto's names), the trainer config to build and where from."""

    gaussians: Dict[str, torch.Tensor]
    other_state: Dict[str, torch.Tensor]
    trainer: object
    description: Dict[str, object]
    step: int


def _check_cameras(data: Path, flag: str, camera_files: Tuple[str, ...] = ("transforms.json",)) -> Path:
    """The scene folder of a dataset; refuses one without cameras (none of `camera_files`: transforms.json for
    nerfstudio-data, transforms_train.json for blender-data; nothing is checked for other dataparsers)."""
    data = Path(data)
    if data.is_file():
        return data.parent
    if camera_files and not any((data / name).is_file() for name in camera_files):
        raise LiftError(f"{flag} {data}: no cameras (no {' or '.join(camera_files)}); lifting needs the capture's "
                        f"training views and cameras: pass the dataset the capture was trained on")  # fmt: skip
    return data


CAMERA_FILES = {
    "NerfstudioDataParserConfig": ("transforms.json",),
    "BlenderDataParserConfig": ("transforms_train.json",),
}
"""The file that holds a dataparser's cameras (the dataparsers whose layout is checked before loading)."""


def _copy_shared_fields(target, source) -> None:
    """Set every dataclass field of `target` that `source` also has (except `_target`) to the source's value."""
    names = {f.name for f in dataclasses.fields(source)} if dataclasses.is_dataclass(source) else set()
    for item in dataclasses.fields(target):
        if item.name != "_target" and item.name in names:
            setattr(target, item.name, getattr(source, item.name))


def run_source(config_path: Path, cache_dir_name: str) -> Source:
    """The Gaussians of a splatfacto / ilov3splat run's latest checkpoint and an ilov3splat config mirroring the run."""
    import yaml

    from ilov3splat_ns.ilov3splat_config import ilov3splat_trainer_config
    from ilov3splat_ns.trained_run import resolve_run_paths, run_checkpoints

    config_path = Path(config_path)
    if not config_path.is_file():
        raise LiftError(f"--load-config {config_path}: no such file; pass a trained run's config.yml")
    source = yaml.load(config_path.read_text(encoding="utf8"), Loader=yaml.Loader)
    method = str(getattr(source, "method_name", "unknown"))
    if method not in GAUSSIAN_METHODS or not hasattr(source, "pipeline"):
        raise LiftError(f"--load-config {config_path}: a {method!r} run has no Gaussians to lift; pass a splatfacto or "
                        f"ilov3splat run (or --ply with --data)")  # fmt: skip
    checkpoints = run_checkpoints(config_path.parent / "nerfstudio_models")
    if not checkpoints:
        raise LiftError(f"{config_path.parent / 'nerfstudio_models'}: no checkpoint (step-*.ckpt); train the run first")
    source = resolve_run_paths(source, config_path)
    manager = source.pipeline.datamanager
    data = manager.data if getattr(manager, "data", None) is not None else manager.dataparser.data
    camera_files = CAMERA_FILES.get(type(manager.dataparser).__name__, ())
    scene = _check_cameras(Path(data), f"{config_path}: the run's data", camera_files)

    trainer = ilov3splat_trainer_config()
    _copy_shared_fields(trainer.pipeline.model, source.pipeline.model)
    _copy_shared_fields(trainer.pipeline.datamanager, manager)
    trainer.pipeline.datamanager.data = None
    trainer.pipeline.datamanager.dataparser = manager.dataparser
    trainer.pipeline.datamanager.dataparser.data = scene if Path(data).is_dir() else Path(data)
    trainer.pipeline.datamanager.cache_dir_name = cache_dir_name
    trainer.experiment_name = str(source.experiment_name)

    checkpoint = check_checkpoint_file(checkpoints[-1])
    register_safe_globals()
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)["pipeline"]
    state = {key[len("module.") :] if key.startswith("module.") else key: value for key, value in state.items()}
    model_state = {key[len("_model.") :]: value for key, value in state.items() if key.startswith("_model.")}
    missing = [name for name in GAUSSIAN_PARAMETERS if f"gauss_params.{name}" not in model_state]
    if missing:
        raise LiftError(f"{checkpoint}: no Gaussians ({', '.join('gauss_params.' + m for m in missing)} missing); "
                        f"pass a splatfacto or ilov3splat checkpoint")  # fmt: skip
    gaussians = {name: model_state.pop(f"gauss_params.{name}").float() for name in GAUSSIAN_PARAMETERS}
    other = {key: value for key, value in model_state.items() if not key.startswith("gauss_params.")}
    step = int(checkpoint.name[len("step-") : -len(".ckpt")])
    description = {"kind": "run", "method": method, "config": str(config_path.resolve()), "checkpoint": str(checkpoint.resolve()),
                   "checkpoint_bytes": checkpoint.stat().st_size, "checkpoint_mtime": int(checkpoint.stat().st_mtime)}  # fmt: skip
    return Source(gaussians, other, trainer, description, step)


def read_3dgs_ply(path: Path) -> Dict[str, torch.Tensor]:
    """splatfacto's parameters of a standard 3DGS PLY (INRIA's layout, as splatfacto and gsplat export it):
    means [N, 3], scales (log) [N, 3], quats (w, x, y, z) [N, 4], opacities (logits) [N, 1], features_dc [N, 3],
    features_rest [N, K - 1, 3]."""
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise LiftError(f"--ply {path}: no such file; pass a 3DGS point_cloud.ply")
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"]
    except Exception as err:  # plyfile raises several types for a damaged or non-PLY file
        raise LiftError(
            f"--ply {path}: not a readable PLY with a vertex element ({type(err).__name__}: {err})"
        ) from None
    names = set(vertex.data.dtype.names or ())
    needed = ["x", "y", "z", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
              "f_dc_0", "f_dc_1", "f_dc_2"]  # fmt: skip
    missing = [name for name in needed if name not in names]
    if missing:
        raise LiftError(f"--ply {path}: not a 3DGS PLY, vertex properties {', '.join(missing)} are missing (a point "
                        f"cloud has no opacities, scales or rotations); pass the trained Gaussians' PLY")  # fmt: skip

    def columns(*keys: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(vertex[key], dtype=np.float32) for key in keys], axis=1))

    rest_names = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n.split("_")[-1]))
    num_points = len(vertex.data)
    if len(rest_names) % 3:
        raise LiftError(f"--ply {path}: {len(rest_names)} f_rest_* properties, not a multiple of 3 (RGB)")
    rest = columns(*rest_names) if rest_names else torch.zeros(num_points, 0)
    quats = torch.nn.functional.normalize(columns("rot_0", "rot_1", "rot_2", "rot_3"), dim=-1)
    return {
        "means": columns("x", "y", "z"),
        "scales": columns("scale_0", "scale_1", "scale_2"),
        "quats": quats,
        "opacities": columns("opacity"),
        "features_dc": columns("f_dc_0", "f_dc_1", "f_dc_2"),
        # INRIA's PLY stores the rest channel-major: f_rest_{c (K-1) + k}
        "features_rest": rest.reshape(num_points, 3, -1).transpose(1, 2).contiguous(),
    }


def ply_source(path: Path, data: Optional[Path], cache_dir_name: str) -> Source:
    """A 3DGS PLY and its dataset: the dataparser keeps the cameras' own frame (no re-orientation or scaling), which
    is the PLY's."""
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from ilov3splat_ns.ilov3splat_config import ilov3splat_trainer_config

    if data is None:
        raise LiftError("--ply needs --data: the nerfstudio dataset (cameras, images, semantic cache) of the capture")
    scene = _check_cameras(data, "--data").resolve()  # recorded in the lifted run's config.yml: absolute
    gaussians = read_3dgs_ply(path)
    trainer = ilov3splat_trainer_config()
    trainer.pipeline.datamanager.dataparser = NerfstudioDataParserConfig(
        data=scene, orientation_method="none", center_method="none", auto_scale_poses=False, scale_factor=1.0
    )
    trainer.pipeline.datamanager.cache_dir_name = cache_dir_name
    degree = int(round(np.sqrt(gaussians["features_rest"].shape[1] + 1))) - 1
    trainer.pipeline.model.sh_degree = degree
    trainer.experiment_name = scene.name
    stat = Path(path).stat()
    description = {"kind": "ply", "ply": str(Path(path).resolve()), "data": str(scene.resolve()),
                   "ply_bytes": stat.st_size, "ply_mtime": int(stat.st_mtime)}  # fmt: skip
    return Source(gaussians, {}, trainer, description, 0)


# ----------------------------------------------------------------------------------------------------------------
# The lift


def _settings_key(config: LiftConfig, source: Source) -> str:
    """What the summed views depend on: the source and the settings that change the sums."""
    settings = {"source": source.description, "cache": config.cache_dir_name, "rank": config.rank,
                "assign_fraction": config.assign_fraction, "seed": config.seed}  # fmt: skip
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _load_state(path: Path, key: str, device: torch.device) -> Optional[LiftAccumulator]:
    try:
        with np.load(path, allow_pickle=False) as saved:
            if str(saved["key"]) != key:
                return None
            return LiftAccumulator.from_state({name: saved[name] for name in saved.files}, device)
    except (OSError, ValueError, KeyError):
        return None


def _save_state(path: Path, accumulator: LiftAccumulator, key: str) -> None:
    with atomic_open(path) as handle:
        np.savez(handle, key=np.array(key), **accumulator.state())


def lift(config: LiftConfig) -> Path:
    """Lift the cache onto the capture's Gaussians and write the run; returns the lifted run's config.yml."""
    import yaml

    start = time.perf_counter()
    if (config.load_config is None) == (config.ply is None):
        raise LiftError("pass one capture: --load-config RUN/config.yml (splatfacto or ilov3splat) or --ply FILE --data "
                        "SCENE")  # fmt: skip
    for name in ("rank", "instance_dim"):
        if getattr(config, name) < 1:
            raise LiftError(f"--{name.replace('_', '-')} {getattr(config, name)}: must be at least 1")
    for name in ("mask_weight", "assign_fraction", "min_iou"):
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise LiftError(f"--{name.replace('_', '-')} {getattr(config, name)}: must lie in [0, 1]")
    if config.device == "cuda" and not torch.cuda.is_available():
        raise LiftError("--device cuda: no CUDA device here; pass --device cpu (or auto)")
    device = torch.device("cuda" if config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
                          else "cpu")  # fmt: skip
    if config.load_config is not None:
        source = run_source(config.load_config, config.cache_dir_name)
    else:
        source = ply_source(config.ply, config.data, config.cache_dir_name)
    trainer = source.trainer
    dataparser = trainer.pipeline.datamanager.dataparser
    data = Path(dataparser.data)
    scene_dir = data if data.is_dir() else data.parent
    cache = SemanticCache.open(scene_dir, config.cache_dir_name)

    trainer.method_name = "ilov3splat"
    trainer.experiment_name = config.experiment_name or trainer.experiment_name or scene_dir.name
    trainer.timestamp = config.timestamp
    trainer.output_dir = Path(config.output_dir).resolve()
    trainer.relative_model_dir = Path("nerfstudio_models")
    trainer.vis = "tensorboard"
    run_dir = trainer.get_base_dir()
    key = _settings_key(config, source)
    done_marker = run_dir / "lift.json"
    if done_marker.is_file() and (run_dir / "config.yml").is_file():
        try:
            if json.loads(done_marker.read_text(encoding="utf8")).get("key") == key:
                print(f"{run_dir / 'config.yml'}: already lifted with these settings (delete the folder to redo)")
                return run_dir / "config.yml"
        except ValueError:
            pass

    trainer.pipeline.datamanager.require_semantics = True  # our own cache, every training view in it
    trainer.pipeline.datamanager.langsplat_features = False
    model_config = trainer.pipeline.model
    model_config.semantics = True
    model_config.language_source = "lifted"
    model_config.instance_dim = config.instance_dim
    model_config.rasterizer_backend = "auto"

    state_path = run_dir / STATE_FILE
    accumulator = _load_state(state_path, key, device) if state_path.is_file() else None
    with status("Opening the capture and its semantic cache"):
        stems = cache.stems
        if accumulator is None:
            basis = scene_basis((cache.view(stem) for stem in stems), config.rank, seed=config.seed).to(device)
        else:
            basis = accumulator.basis
        model_config.lifted_rank = int(basis.shape[0])
        model_config.lifted_pyramid_scales = tuple(cache.pyramid_scales or ())
        pipeline = trainer.pipeline.setup(device=device, test_mode="val")
        pipeline.eval()
    model = pipeline.model
    _load_gaussians(model, source)
    claim_output_folder(run_dir, COMMAND)  # after every check of the input: a refused input writes nothing
    setup_s = time.perf_counter() - start

    dataset = pipeline.datamanager.train_dataset
    names = [Path(f).stem for f in dataset._dataparser_outputs.image_filenames]
    if not names:
        raise LiftError(f"{scene_dir}: the dataset has no training views (cameras); lifting needs them")
    if accumulator is None:
        accumulator = LiftAccumulator(model.num_points, basis, model_config.lifted_pyramid_scales,
                                      config.assign_fraction)  # fmt: skip
    todo = [i for i, name in enumerate(names) if name not in set(accumulator.done)]
    if len(todo) < len(names):
        print(f"resuming: {len(names) - len(todo)} of {len(names)} views already summed ({state_path})")
    last_save = time.perf_counter()
    votes_start = time.perf_counter()
    for i in track(todo, f"Lifting {len(names)} views onto {model.num_points} Gaussians"):
        camera = dataset.cameras[i : i + 1]
        view = cache.view(names[i])
        height, width = int(camera.height.item()), int(camera.width.item())
        indicators = mask_indicators(view_mask_pixels(view, height, width), view.num_masks)
        out = model.blending_weight_sums(camera, indicators)
        accumulator.add_view(names[i], out["sums"], out["means2d"], out["radii"], view, height, width)
        if time.perf_counter() - last_save > config.save_every_s:
            _save_state(state_path, accumulator, key)
            last_save = time.perf_counter()
    votes_s = time.perf_counter() - votes_start

    instances_start = time.perf_counter()
    mask_instance, num_instances = associate_masks(accumulator.assignments, accumulator.visible,
                                                   accumulator.mask_view, model.num_points, config.min_iou)  # fmt: skip
    features = instance_features(accumulator.assignments, mask_instance, num_instances, accumulator.total,
                                 config.instance_dim, config.seed)  # fmt: skip
    instances_s = time.perf_counter() - instances_start
    with torch.no_grad():
        model.gauss_params["lifted_language"].data.copy_(accumulator.codes(config.mask_weight).to(device))
        model.gauss_params["instance_features"].data.copy_(features.to(device))
        model.lifted_language.basis.copy_(basis.to(device))
    seen = int((accumulator.total >= 1e-3).sum())
    record = {
        "command": COMMAND, "key": key, "source": source.description, "cache": str(cache.root),
        "producer": cache.producer, "views": len(names), "gaussians": model.num_points, "gaussians_seen": seen,
        "masks": accumulator.num_masks, "instances": num_instances,
        "largest_instances": sorted(instance_sizes(accumulator.assignments, mask_instance, num_instances).tolist(),
                                    reverse=True)[:20],
        "settings": {"rank": int(basis.shape[0]), "rank_asked": config.rank, "mask_weight": config.mask_weight,
                     "assign_fraction": config.assign_fraction, "min_iou": config.min_iou,
                     "instance_dim": config.instance_dim, "seed": config.seed},
        "device": str(device),
    }  # fmt: skip
    model.lift_record = json.loads(json.dumps(record))

    checkpoint_dir = run_dir / "nerfstudio_models"
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    for stale in checkpoint_dir.glob("step-*"):  # an earlier lift's (this folder is ours: claim_output_folder)
        stale.unlink()
    checkpoint = checkpoint_dir / f"step-{source.step:09d}.ckpt"
    with atomic_open(checkpoint) as handle:
        torch.save({"step": source.step, "pipeline": pipeline.state_dict(), "optimizers": {}, "scalers": {}}, handle)
    config_path = run_dir / "config.yml"
    trainer.load_dir = None
    atomic_write_text(config_path, yaml.dump(trainer))
    lift_s = time.perf_counter() - start

    from ilov3splat_ns.trained_run import TrainedRun

    clustering_start = time.perf_counter()
    run = TrainedRun(pipeline, checkpoint, config_path)
    labels = run.clustering(pipeline.config.semantic_eval.clustering
                            if hasattr(pipeline.config, "semantic_eval") else None)  # fmt: skip
    clustering_s = time.perf_counter() - clustering_start
    record["timings_s"] = {"lift": round(lift_s, 2), "setup": round(setup_s, 2), "views": round(votes_s, 2),
                           "instances": round(instances_s, 2), "clustering": round(clustering_s, 2)}  # fmt: skip
    record["decoded_instances"] = int(labels.num_instances)
    if device.type == "cuda":
        record["peak_cuda_memory_mib"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    atomic_write_text(done_marker, json.dumps(record, indent=2) + "\n")
    if state_path.exists():
        os.remove(state_path)
    print(f"lifted {len(names)} views onto {model.num_points} Gaussians ({seen} seen) in {lift_s:.1f} s: "
          f"{accumulator.num_masks} masks -> {num_instances} associated instances, {labels.num_instances} after "
          f"clustering ({clustering_s:.1f} s)")  # fmt: skip
    print(f'query it: ilov3splat-query --load-config {config_path} "your query"')
    return config_path


def _load_gaussians(model, source: Source) -> None:
    """Put the source's Gaussians (and its other matching parameters: background, camera adjustments) into the
    lifted model, whose own lifted values start at zero."""
    num_points = source.gaussians["means"].shape[0]
    if num_points == 0:
        raise LiftError(f"{source.description.get('checkpoint') or source.description.get('ply')}: no Gaussians")
    state = model.state_dict()
    for name, value in source.gaussians.items():
        expected = tuple(state[f"gauss_params.{name}"].shape[1:])
        if name == "features_rest" and tuple(value.shape[1:]) != expected:
            raise LiftError(f"the capture's SH coefficients {tuple(value.shape[1:])} do not fit sh_degree "
                            f"{model.config.sh_degree} ({expected})")  # fmt: skip
        state[f"gauss_params.{name}"] = value.reshape(num_points, *expected)
    for name in list(state):
        if name.startswith("gauss_params.") and name[len("gauss_params.") :] not in source.gaussians:
            state[name] = torch.zeros(num_points, *state[name].shape[1:])
    for name, value in source.other_state.items():
        if name in state and isinstance(value, torch.Tensor) and tuple(value.shape) == tuple(state[name].shape):
            state[name] = value
    model.load_state_dict(state)
    model.to(model.device)


def main(config: LiftConfig) -> None:
    lift(config)


def entrypoint() -> None:
    run_cli(main, LiftConfig)


if __name__ == "__main__":
    entrypoint()
