"""The `ilov3splat` method for `ns-train`, registered through the `nerfstudio.method_configs` entry point.

Built from nerfstudio's components directly (not from `nerfstudio.configs.method_configs`, whose import during
method discovery is circular). Importing it registers the checkpoints' safe globals (`utils.checkpoints`).
"""

from __future__ import annotations

import torch
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from ilov3splat_ns.data.datamanager import Ilov3SplatDataManagerConfig
from ilov3splat_ns.evaluation.pipeline import Ilov3SplatPipelineConfig
from ilov3splat_ns.ilov3splat_model import Ilov3SplatModelConfig
from ilov3splat_ns.utils.checkpoints import register_safe_globals
from ilov3splat_ns.utils.optimizers import FusedAdamOptimizerConfig as AdamConfig

# ns-eval, ns-viewer, ns-render and resuming ns-train import this module (the entry point) before they load a
# checkpoint: allow-list the numpy scalars nerfstudio saves, so torch's weights-only loader reads our checkpoints.
register_safe_globals()

MAX_ITERATIONS = 30000


def gaussian_optimizers(max_steps: int = MAX_ITERATIONS) -> dict:
    """Splatfacto's optimiser groups and rates, plus the semantic ones (paper: 0.0025 for the per-Gaussian
    colour/feature groups, 0.001 for the MLPs; the hash grid takes Instant-NGP's customary 0.01). Adam is fused on
    CUDA (`utils/optimizers.py`): one kernel per group and step, no parameter-sized temporary."""
    return {
        "means": {
            "optimizer": AdamConfig(lr=1.6e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=max_steps),
        },
        "features_dc": {"optimizer": AdamConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "features_rest": {"optimizer": AdamConfig(lr=0.0025 / 20, eps=1e-15), "scheduler": None},
        "opacities": {"optimizer": AdamConfig(lr=0.05, eps=1e-15), "scheduler": None},
        "scales": {"optimizer": AdamConfig(lr=0.005, eps=1e-15), "scheduler": None},
        "quats": {"optimizer": AdamConfig(lr=0.001, eps=1e-15), "scheduler": None},
        "instance_features": {"optimizer": AdamConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "dino_features": {"optimizer": AdamConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "language_grid": {"optimizer": AdamConfig(lr=0.01, eps=1e-15), "scheduler": None},
        "semantic_mlps": {"optimizer": AdamConfig(lr=0.001, eps=1e-15), "scheduler": None},
        # the learned background colour (logits; the model's `background`), initialised from the images' border
        "background": {"optimizer": AdamConfig(lr=0.01, eps=1e-15), "scheduler": None},
        "camera_opt": {
            "optimizer": AdamConfig(lr=1e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=5e-7, max_steps=max_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
        "bilateral_grid": {
            "optimizer": AdamConfig(lr=2e-3, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=1e-4, max_steps=max_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
    }


def ilov3splat_trainer_config() -> TrainerConfig:
    """`ns-train ilov3splat`: splatfacto's schedule; trains on CUDA when present, else on the CPU."""
    return TrainerConfig(
        method_name="ilov3splat",
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=MAX_ITERATIONS,
        mixed_precision=False,
        machine=MachineConfig(device_type="cuda" if torch.cuda.is_available() else "cpu"),
        pipeline=Ilov3SplatPipelineConfig(
            datamanager=Ilov3SplatDataManagerConfig(
                dataparser=NerfstudioDataParserConfig(load_3D_points=True),
                cache_images_type="uint8",
            ),
            model=Ilov3SplatModelConfig(),
        ),
        optimizers=gaussian_optimizers(),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


ilov3splat_method = MethodSpecification(
    config=ilov3splat_trainer_config(),
    description="Ilov3Splat: instance-level, open-vocabulary scene understanding on Gaussian Splatting.",
)
