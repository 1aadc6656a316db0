"""Captures for `ilov3splat-lift` made from a trained run (tests/test_lift.py): a splatfacto-format run (splatfacto's
config and parameter names, nothing else) and a standard 3DGS PLY in the dataset's own frame."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

GAUSSIANS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")


def run_gaussians(config: Path) -> dict:
    """({name: tensor} of the six splatfacto parameters of a run's last checkpoint (training frame), its step)."""
    checkpoint = sorted((Path(config).parent / "nerfstudio_models").glob("step-*.ckpt"))[-1]
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    return {name: state["pipeline"][f"_model.gauss_params.{name}"] for name in GAUSSIANS}, state["step"]


def write_splatfacto_run(config: Path, root: Path) -> Path:
    """A splatfacto run with the Gaussians of `config`'s run: config.yml (method splatfacto, SplatfactoModelConfig,
    nerfstudio's FullImageDatamanager and VanillaPipeline, the same dataparser) and a checkpoint holding only
    splatfacto's parameters (`_model.gauss_params.*`). Returns its config.yml."""
    import yaml
    from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanagerConfig
    from nerfstudio.models.splatfacto import SplatfactoModelConfig
    from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

    source = yaml.load(Path(config).read_text(), Loader=yaml.Loader)
    model = SplatfactoModelConfig()
    for item in dataclasses.fields(model):
        if item.name != "_target":
            setattr(model, item.name, getattr(source.pipeline.model, item.name))
    manager = FullImageDatamanagerConfig(dataparser=source.pipeline.datamanager.dataparser)
    source.pipeline = VanillaPipelineConfig(datamanager=manager, model=model)
    source.method_name, source.output_dir, source.experiment_name, source.timestamp = "splatfacto", root, "sf", "run"
    run_dir = Path(root) / "sf" / "splatfacto" / "run"
    (run_dir / "nerfstudio_models").mkdir(parents=True)
    (run_dir / "config.yml").write_text(yaml.dump(source))
    gaussians, step = run_gaussians(config)
    state = {f"_model.gauss_params.{name}": value for name, value in gaussians.items()}
    torch.save({"step": step, "pipeline": state, "optimizers": {}, "scalers": {}},
               run_dir / "nerfstudio_models" / f"step-{step:09d}.ckpt")  # fmt: skip
    return run_dir / "config.yml"


def write_3dgs_ply(gaussians: dict, transform: np.ndarray, scale: float, path: Path, drop=()) -> Path:
    """INRIA's 3DGS PLY of training-frame Gaussians, mapped back to the dataset's frame (x_train = scale (R x + t)):
    means, log scales, quaternions (w, x, y, z), opacity logits, SH (f_rest channel-major). `drop`: properties left
    out (a bad PLY)."""
    from plyfile import PlyData, PlyElement

    rotation, translation = transform[:, :3], transform[:, 3]
    means = (gaussians["means"].double().numpy() / scale - translation) @ rotation
    scales = gaussians["scales"].double().numpy() - np.log(scale)
    quats = torch.nn.functional.normalize(gaussians["quats"].double(), dim=-1).numpy()
    # rotate each Gaussian's frame by R^T: q' = q(R^T) * q
    w, x, y, z = _matrix_quaternion(rotation.T)
    a = np.stack([w * quats[:, 0] - x * quats[:, 1] - y * quats[:, 2] - z * quats[:, 3],
                  w * quats[:, 1] + x * quats[:, 0] + y * quats[:, 3] - z * quats[:, 2],
                  w * quats[:, 2] - x * quats[:, 3] + y * quats[:, 0] + z * quats[:, 1],
                  w * quats[:, 3] + x * quats[:, 2] - y * quats[:, 1] + z * quats[:, 0]], axis=1)  # fmt: skip
    rest = gaussians["features_rest"].double().numpy()  # [N, K-1, 3]
    columns = {"x": means[:, 0], "y": means[:, 1], "z": means[:, 2], "opacity": gaussians["opacities"].numpy()[:, 0]}
    columns.update({f"scale_{i}": scales[:, i] for i in range(3)})
    columns.update({f"rot_{i}": a[:, i] for i in range(4)})
    columns.update({f"f_dc_{i}": gaussians["features_dc"].numpy()[:, i] for i in range(3)})
    flat_rest = rest.transpose(0, 2, 1).reshape(rest.shape[0], -1)
    columns.update({f"f_rest_{i}": flat_rest[:, i] for i in range(flat_rest.shape[1])})
    names = [name for name in columns if name not in drop]
    table = np.empty(means.shape[0], dtype=[(name, "f4") for name in names])
    for name in names:
        table[name] = columns[name]
    PlyData([PlyElement.describe(table, "vertex")]).write(str(path))
    return Path(path)


def _matrix_quaternion(matrix: np.ndarray):
    """(w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(matrix).as_quat()
    return w, x, y, z
