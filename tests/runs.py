"""The trained runs of the tests, defined once: each recipe (a registered ns-train method, its iteration count and the
settings the tests change) is trained at most once per test session, in-process through nerfstudio's trainer as
nerfstudio's own tests do (`TrainerConfig` -> `train_loop`: `trainer.setup()`, `trainer.train()`), by the
session fixtures of conftest.py. Only tests/test_training_e2e.py runs `ns-train` as a subprocess (the console
script, its flags and resume).

    SEMANTIC      demo-size joint run (300 steps): semantic training, open vocabulary, evaluation, object map
    OPEN_BACKDROP the held-out open-backdrop variant at CI size (learned background, per-view bars)
    TINY          40 steps on the small scene in the LERF-OVS layout: viewer, LERF-layout evaluation, reliability
    TINY_RGB      5 RGB-only steps (no semantic heads): the viewer's "no semantic heads" path
    TINY_SCANNET  30 steps on the small scene in the ScanNet layout: ScanNet-layout evaluation
    TINY_ALT_CACHE 20 steps on a cache in another folder (test_training_e2e trains it on its own copy of the scene)
    LIFT_RGB      an RGB-only run on the demo scene at 112x84, the capture ilov3splat-lift lifts (test_lift)

Tests that write into a run (clusterings, query answers) work on a `copy_run` of it.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Sequence

from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, open_backdrop_scene


@dataclass(frozen=True)
class RunRecipe:
    """One trained run of the tests: a registered method, its iterations and the settings that differ from it."""

    method: str
    """Registered ns-train method: "ilov3splat" or its short CPU variant "ilov3splat-short"."""
    iterations: int
    """--max-num-iterations."""
    settings: Dict[str, Any] = field(default_factory=dict)
    """TrainerConfig attributes by dotted path (the ns-train flag without `--`, `_` for `-`): value."""
    steps_per_save: int = 0
    """--steps-per-save (0: only the final checkpoint)."""


SMALL_SCENE = SyntheticSceneConfig(seed=3, num_views=12, width=64, height=48)
"""conftest's `small_scene`: 12 views 64x48 (the smallest that nerfstudio splits into train and eval)."""

SEMANTIC_SCENE = SyntheticSceneConfig(seed=0, num_views=20, width=112, height=84)
"""The demo's scene (seed 0) at 112x84, 18 train and 2 eval views."""
SEMANTIC = RunRecipe("ilov3splat-short", 300, {
    # 300 steps, semantic losses from 100 (500 from 150 until 2026-12-18): every bar of the tests that read this run
    # held unchanged at the shorter recipe (docs/performance.md "Test suite").
    "pipeline.model.semantic_start_step": 100,
    # The semantic bars were set before the short recipe gained flat seeds and the opacity penalty (made for the
    # open backdrop's skirt): this run keeps splatfacto's round seeds and no penalty.
    "pipeline.model.seed_normal_scale": 1.0,
    "pipeline.model.opacity_reg_weight": 0.0,
})  # fmt: skip

OPEN_BACKDROP_SCENE = open_backdrop_scene(seed=0, num_views=20, width=80, height=80, num_sparse_points=3000)
"""CI size of the held-out variant: 18 train and 2 eval views (nerfstudio's 0.9 split) at 80x80, 3k seed points."""
OPEN_BACKDROP = RunRecipe("ilov3splat-short", 250, {"pipeline.model.semantic_start_step": 100})
"""250 steps, semantic losses from 100 (300 until 2026-12-21, 400 from 130 until 2026-12-18): its bars held unchanged.
Measured 300 -> 250 steps (bar): best eval view 30.40 -> 29.68 dB (28), backdrop within 0.05 of its colour 0.971 ->
0.956 (0.9), selection mIoU 0.887 -> 0.869 (0.8), worst view 0.876 -> 0.853 (0.7), instance mIoU 0.982 -> 0.976 (0.9);
the 25 dB strict xfail still fails (worst view 24.37 -> 24.12 dB)."""

TINY_SETTINGS = {
    "pipeline.model.warmup_length": 5,
    "pipeline.model.refine_every": 5,
    "pipeline.model.semantic_start_step": 5,  # the joint model, not only RGB
    "pipeline.model.language_field.grids.grids.0.log2_hashmap_size": 12,
    "pipeline.model.language_field.grids.grids.1.log2_hashmap_size": 12,
}
"""A few steps of the joint model on the small scene (test_training_e2e's ns-train flags)."""
# A short run has few Gaussians: small clusters, so that there are instances to score.
TINY_EVAL = {"pipeline.semantic_eval.clustering.min_cluster_size": 10,
             "pipeline.semantic_eval.clustering.min_instance_size": 5}  # fmt: skip
TINY = RunRecipe("ilov3splat", 40, {**TINY_SETTINGS, **TINY_EVAL}, steps_per_save=10)
TINY_RGB = RunRecipe("ilov3splat", 5, {**TINY_SETTINGS, "pipeline.model.semantics": False})
TINY_SCANNET = RunRecipe("ilov3splat", 30, {**TINY_SETTINGS, **TINY_EVAL})
TINY_ALT_CACHE = RunRecipe("ilov3splat", 20, {**TINY_SETTINGS, "pipeline.datamanager.cache_dir_name": "alt_cache"})
"""20 steps on a semantic cache in another folder (test_training_e2e: the cache's widths flow to the query)."""
TINY_LERF_NAME = "tabletop"
"""The LERF-OVS scene name of the TINY run's folder (its labels: <root>/label/tabletop)."""


def _assign(target: Any, path: Sequence[str], value: Any) -> None:
    """Set target.a.b.c (numeric parts index tuples) to value; an unknown name raises instead of adding it."""
    head, rest = path[0], path[1:]
    child = target[int(head)] if isinstance(target, tuple) else getattr(target, head)
    if rest:
        _assign(child, rest, value)
    elif isinstance(target, tuple):
        raise TypeError(f"cannot replace a tuple element ({head}) by itself; set one of its fields")
    else:
        setattr(target, head, value)


def trainer_config(recipe: RunRecipe, data: Path, output_dir: Path, dataparser: Any = None, experiment: str = "run"):
    """The recipe's TrainerConfig, as `ns-train METHOD --output-dir OUTPUT_DIR --experiment-name EXPERIMENT
    --timestamp run --vis tensorboard [settings] DATAPARSER --data DATA` builds it; `dataparser`: a dataparser
    config (the method's nerfstudio-data one by default)."""
    from ilov3splat_ns.ilov3splat_config import ilov3splat_short_trainer_config, ilov3splat_trainer_config

    builders = {"ilov3splat": ilov3splat_trainer_config, "ilov3splat-short": ilov3splat_short_trainer_config}
    config = builders[recipe.method]()
    if dataparser is not None:
        config.pipeline.datamanager.dataparser = dataparser
    config.pipeline.datamanager.dataparser.data = Path(data)
    config.output_dir = Path(output_dir)
    config.experiment_name = experiment
    config.timestamp = "run"
    config.vis = "tensorboard"
    config.max_num_iterations = recipe.iterations
    if recipe.steps_per_save:
        config.steps_per_save = recipe.steps_per_save
    for name, value in recipe.settings.items():
        _assign(config, name.split("."), value)
    return config


def train(config) -> Path:
    """Train in this process as `ns-train` does (config.yml saved first, then nerfstudio's `train_loop`); returns the
    run's config.yml. The event writers the trainer registered are dropped afterwards (nerfstudio keeps them in a
    module-level list, so a later run would log into this one's files)."""
    from nerfstudio.scripts.train import train_loop
    from nerfstudio.utils import writer

    config.set_timestamp()
    config.save_config()
    writers = list(writer.EVENT_WRITERS)
    try:
        train_loop(local_rank=0, world_size=1, config=config)
    finally:
        writer.EVENT_WRITERS[:] = writers
    return config.get_base_dir() / "config.yml"


def ns_eval(config: Path, output_path: Path, render_output_path: Path = None) -> dict:
    """`ns-eval --load-config CONFIG --output-path OUTPUT_PATH [--render-output-path ...]` in this process; returns
    the saved JSON's "results"."""
    import json

    from nerfstudio.scripts.eval import ComputePSNR

    ComputePSNR(load_config=config, output_path=output_path, render_output_path=render_output_path).main()
    return json.loads(Path(output_path).read_text())["results"]


def ns_train_console(*args) -> int:
    """`ns-train ARGS` in this process: nerfstudio's console entry point with `sys.argv[0]` "ns-train", so that our
    errors read as under the console script (`utils.cli.under_nerfstudio_cli`); returns its exit code as `console`
    does. For the runs that stop before training (bad input): one interpreter less than a subprocess (an ns-* start
    imports nerfstudio's every method, ~14 s on one core). Read its output with pytest's capsys."""
    import sys

    from nerfstudio.scripts.train import entrypoint

    argv = sys.argv
    sys.argv = ["ns-train", *(str(a) for a in args)]
    try:
        with restoring_writers():
            return _exit_code(entrypoint)
    finally:
        sys.argv = argv


def copy_run(config: Path, root: Path) -> Path:
    """A copy of a run under `root`, for a test that writes into it; returns the copy's config.yml. Its
    experiment/method/timestamp folders are kept and its saved output_dir is `root`, so nerfstudio's `eval_setup`
    (ns-viewer, ns-eval) reads the copy's checkpoints. Cheap: the tests' runs are a few MB."""
    import yaml

    run_dir = Path(config).parent
    target = Path(root) / run_dir.relative_to(run_dir.parents[2])
    shutil.copytree(run_dir, target)
    saved = yaml.load((target / "config.yml").read_text(), Loader=yaml.Loader)
    saved.output_dir = Path(root)
    (target / "config.yml").write_text(yaml.dump(saved), "utf8")
    return target / "config.yml"


def console(main, config_type, *args) -> int:
    """A console script in this process (`utils.cli.run_cli` with `args`, as its entry point runs it); returns its
    exit code (0, or the SystemExit's: 2 for a user error). Read its output with pytest's capsys."""
    from ilov3splat_ns.utils.cli import run_cli

    return _exit_code(lambda: run_cli(main, config_type, [str(a) for a in args]))


def _exit_code(script) -> int:
    """Run a console script's body: 0, or the code of the SystemExit it raised (1 for one that is no number)."""
    try:
        script()
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else 1
    return 0


LIFT_RGB = RunRecipe("ilov3splat-short", 200, {"pipeline.model.semantics": False})
"""An RGB-only capture of SEMANTIC_SCENE (no semantic heads: what a splatfacto user has) for ilov3splat-lift. 200 steps
(300 until 2026-12-21): test_lift's bars held unchanged. Measured 300 -> 200 (bar): red balls 0.015 / 0.026 -> 0.014 /
0.013 m from their GT centroids (0.05), one table, its median z -0.009 -> -0.010 (|z| < 0.03), its x / y extent 1.557 /
1.557 -> 1.558 / 1.543 m (> 1.0), lifted instance mIoU 0.964 -> 0.972 (0.9), selection mIoU 0.941 -> 0.919 (0.85)."""
LIVE = RunRecipe("ilov3splat", 300, {**TINY_SETTINGS, "pipeline.model.densify_grad_thresh": 0.003})
"""test_live_clustering's live panel: the joint model on the small scene, driven while it trains (refined every 5 steps,
fewer splits than TINY so that it stays a few thousand Gaussians); the iterations are a bound, the test stops
training once its checks are done."""


def live_trainer(config):
    """The recipe's nerfstudio Trainer set up in this process as `train` sets it up (config.yml saved), not trained:
    the caller adds its callbacks to `trainer.callbacks` and runs `trainer.train()` inside `restoring_writers()`."""
    from nerfstudio.scripts.train import _set_random_seed

    config.set_timestamp()
    config.save_config()
    _set_random_seed(config.machine.seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def restoring_writers():
    """A context that drops the event writers a trainer registers (see `train`)."""
    import contextlib

    from nerfstudio.utils import writer

    @contextlib.contextmanager
    def restoring():
        writers = list(writer.EVENT_WRITERS)
        try:
            yield
        finally:
            writer.EVENT_WRITERS[:] = writers

    return restoring()
