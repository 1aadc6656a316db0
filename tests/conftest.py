"""Shared fixtures: a small synthetic scene generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Before torch loads OpenMP (tiny_models imports torch): passive waiting and threads from the idle cores, for this
# process and the ns-train / ns-eval subprocesses of the end-to-end tests (docs/performance.md). An
# OMP_NUM_THREADS in the environment wins.
from ilov3splat_ns.utils.threads import apply_thread_policy, thread_env  # noqa: I001

os.environ.update(thread_env())
apply_thread_policy()

from tiny_models import register as register_tiny_models  # noqa: E402

# The few-layer test-only SAM / CLIP / DINO (tests/tiny_models.py), usable as "tiny-test" in every test.
register_tiny_models()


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
