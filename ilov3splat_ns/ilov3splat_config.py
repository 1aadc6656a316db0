"""The `ilov3splat` method for `ns-train` and its short CPU variant `ilov3splat-short`, registered through the
`nerfstudio.method_configs` entry point (as nerfstudio registers `splatfacto-big` beside `splatfacto`).

Built from nerfstudio's components directly (not from `nerfstudio.configs.method_configs`, whose import during
method discovery is circular). Importing it registers the checkpoints' safe globals (`utils.checkpoints`) and gives
nerfstudio's uninstalled-method stubs a cheap caller check (`utils.nerfstudio_startup`: ~5 s off every ns-* start).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import torch
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from ilov3splat_ns.data.datamanager import Ilov3SplatDataManagerConfig
from ilov3splat_ns.evaluation.pipeline import Ilov3SplatPipelineConfig
from ilov3splat_ns.ilov3splat_model import Ilov3SplatModelConfig
from ilov3splat_ns.utils.checkpoints import register_safe_globals
from ilov3splat_ns.utils.nerfstudio_startup import check_stub_caller_by_frame

# ns-eval, ns-viewer, ns-render and resuming ns-train import this module (the entry point) before they load a
# checkpoint: allow-list the numpy scalars nerfstudio saves, so torch's weights-only loader reads our checkpoints.
register_safe_globals()
# nerfstudio's method list imports this module before it builds its 26 uninstalled-method stubs, each of which
# would spend ~0.27 s in inspect.stack(): a frame check instead (utils/nerfstudio_startup.py).
check_stub_caller_by_frame()

MAX_ITERATIONS = 30000


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """nerfstudio's Adam, with torch's fused kernel (CUDA and CPU).

    On CUDA the default (foreach) Adam launches about a dozen kernels per group and step and allocates a temporary
    the size of the group (its sqrt of the second moment): 140 MB for the authors' hash tables, part of the joint
    model's peak memory beside splatfacto's. On the CPU the default is a per-tensor loop over the same passes:
    265 ms per step for those tables' 35M parameters on 2 cores, 50 ms fused. The fused kernel does the update in
    one pass with no temporary; the arithmetic agrees to 1 ulp (tests/test_optimizers.py)."""

    fused: Optional[bool] = None
    """torch's single-kernel Adam; None: on when every parameter is a float tensor on one CUDA or CPU device."""

    def setup(self, params) -> torch.optim.Optimizer:
        """The optimiser over ``params`` (tensors or param-group dicts), built by nerfstudio's own `setup`."""
        params = list(params)
        if self.fused is not None:
            return super().setup(params)
        tensors = [t for p in params for t in (p["params"] if isinstance(p, dict) else [p])]
        devices = {t.device.type for t in tensors}
        fusable = bool(tensors) and all(t.is_floating_point() for t in tensors) and devices in ({"cuda"}, {"cpu"})
        # the resolved choice on a copy: the config itself (saved with the run) keeps None
        return AdamOptimizerConfig.setup(replace(self, fused=True if fusable else None), params)


def gaussian_optimizers(max_steps: int = MAX_ITERATIONS) -> dict:
    """Splatfacto's optimiser groups and rates, plus the semantic ones (paper: 0.0025 for the per-Gaussian
    colour/feature groups, 0.001 for the MLPs; the hash grid takes Instant-NGP's customary 0.01). Adam is fused
    (`FusedAdamOptimizerConfig`): one kernel per group and step, no parameter-sized temporary."""
    return {
        "means": {
            "optimizer": FusedAdamOptimizerConfig(lr=1.6e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=max_steps),
        },
        "features_dc": {"optimizer": FusedAdamOptimizerConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "features_rest": {"optimizer": FusedAdamOptimizerConfig(lr=0.0025 / 20, eps=1e-15), "scheduler": None},
        "opacities": {"optimizer": FusedAdamOptimizerConfig(lr=0.05, eps=1e-15), "scheduler": None},
        "scales": {"optimizer": FusedAdamOptimizerConfig(lr=0.005, eps=1e-15), "scheduler": None},
        "quats": {"optimizer": FusedAdamOptimizerConfig(lr=0.001, eps=1e-15), "scheduler": None},
        "instance_features": {"optimizer": FusedAdamOptimizerConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "dino_features": {"optimizer": FusedAdamOptimizerConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "language_grid": {"optimizer": FusedAdamOptimizerConfig(lr=0.01, eps=1e-15), "scheduler": None},
        "semantic_mlps": {"optimizer": FusedAdamOptimizerConfig(lr=0.001, eps=1e-15), "scheduler": None},
        # the learned background colour (logits; the model's `background`), initialised from the images' border
        "background": {"optimizer": FusedAdamOptimizerConfig(lr=0.01, eps=1e-15), "scheduler": None},
        "camera_opt": {
            "optimizer": FusedAdamOptimizerConfig(lr=1e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=5e-7, max_steps=max_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
        "bilateral_grid": {
            "optimizer": FusedAdamOptimizerConfig(lr=2e-3, eps=1e-15),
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


SHORT_RUN_ITERATIONS = 600
"""`ilov3splat-short`'s default --max-num-iterations (the demo's: a few minutes on 2 CPU cores)."""


def ilov3splat_short_trainer_config() -> TrainerConfig:
    """`ns-train ilov3splat-short`: the short CPU recipe of the demo, `configs/synthetic` and the tests, on a small
    scene (splatfacto's schedule is tuned for 30k iterations). Everything that depends on the iteration count stays a
    flag: `--max-num-iterations`, `--pipeline.model.semantic-start-step` (default a third of the run)."""
    config = ilov3splat_trainer_config()
    config.method_name = "ilov3splat-short"
    config.max_num_iterations = SHORT_RUN_ITERATIONS
    model = config.pipeline.model
    model.semantic_start_step = SHORT_RUN_ITERATIONS // 3
    model.instance_ramp_steps = 100
    # A small scene: smaller hash tables (2^15) and pixel sample keep a CPU iteration short.
    grids = model.language_field.grids
    grids.grids = tuple(replace(grid, log2_hashmap_size=15) for grid in grids.grids)
    model.semantic_pixels = 2048
    # Few iterations: full resolution from the start and densification from step 100.
    model.num_downscales = 0
    model.warmup_length = 100
    model.refine_every = 50
    # Sparse seeds, few steps: flat seeds and a mean-opacity penalty keep surfaces thin (the open backdrop's skirt,
    # docs/performance.md).
    model.seed_normal_scale = 0.1
    model.opacity_reg_weight = 0.05
    return config


ilov3splat_method = MethodSpecification(
    config=ilov3splat_trainer_config(),
    description="Ilov3Splat: instance-level, open-vocabulary scene understanding on Gaussian Splatting.",
)

ilov3splat_short_method = MethodSpecification(
    config=ilov3splat_short_trainer_config(),
    description="Ilov3Splat's short CPU recipe (600 iterations, small hash tables; the demo's).",
)
