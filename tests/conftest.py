"""Shared fixtures: a small synthetic scene generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from tiny_models import register as register_tiny_models

# The few-layer test-only SAM / CLIP / DINO (tests/tiny_models.py), usable as "tiny-test" in every test.
register_tiny_models()

# nerfstudio 1.1.5 checkpoints hold optimiser state that torch >= 2.6's weights-only loader refuses; the
# subprocesses started by the end-to-end tests inherit this.
os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory) -> Path:
    """A 12-view 64×48 synthetic table-top scene (the smallest that nerfstudio splits into train/eval), with its
    oracle semantic cache."""
    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
    from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene

    out = tmp_path_factory.mktemp("scenes") / "small"
    generate_scene(SyntheticSceneConfig(seed=3, num_views=12, width=64, height=48), out)
    build_oracle_cache(OracleCacheConfig(data=out))
    return out
