"""Shared fixtures: a small synthetic scene and the trained runs (recipes in tests/runs.py), each made once per test
session."""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace

import pytest

# Before torch loads OpenMP (tiny_models imports torch): passive waiting and threads from the idle cores, for this
# process and the ns-train / ns-eval subprocesses of the end-to-end tests (docs/performance.md). Under pytest-xdist
# (the README's command runs one worker per core) each worker takes its share of the cores instead: the other
# workers are the load. An OMP_NUM_THREADS in the environment wins.
from ilov3splat_ns.utils.threads import apply_thread_policy, available_cores, thread_env  # noqa: I001

_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
os.environ.update(thread_env(max(1, available_cores() // _WORKERS) if _WORKERS else None))
apply_thread_policy()

from tiny_models import register as register_tiny_models  # noqa: E402

# The few-layer test-only SAM / CLIP / DINO (tests/tiny_models.py), usable as "tiny-test" in every test.
register_tiny_models()


TRAINED_RUN_FIXTURES = {"semantic_run", "open_backdrop_run", "tiny_run", "tiny_rgb_run", "tiny_scannet_run",
                        "lift_rgb_run"}  # fmt: skip
"""The session fixtures below that train: a test that uses one, directly or through another fixture, is `slow`."""

RUN_SECONDS = {
    "semantic_run": 135,
    "open_backdrop_run": 85,
    "lift_rgb_run": 35,
    "tiny_run": 20,
    "tiny_rgb_run": 5,
    "tiny_scannet_run": 10,
}
"""Rough setup time of the larger runs in the README's command (2026-12-21, docs/performance.md "Test suite"): the
order in which the worker groups start. Unlisted runs count 20 s."""

MAX_WORKERS = 4
"""Most pytest-xdist workers `-n auto` starts: the longest group (the semantic run and its tests) bounds the time
beyond that."""


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto`: one worker per core this process may use (its affinity, not the host's count), at most
    MAX_WORKERS."""
    return min(MAX_WORKERS, available_cores())


def _run_groups(items) -> dict:
    """{item: group}: tests that share a trained run, directly or through another test's runs, form one group
    (connected components over the runs they use), so that under pytest-xdist's `--dist loadgroup` each run is
    trained by one worker only. Each group is named after its runs."""
    parent = {}

    def find(name):
        while parent.setdefault(name, name) != name:
            name = parent[name]
        return name

    uses = {item: sorted(TRAINED_RUN_FIXTURES & set(getattr(item, "fixturenames", ()))) for item in items}
    for names in uses.values():
        for name in names:
            parent[find(name)] = find(names[0])
    members = {}
    for name in list(parent):
        members.setdefault(find(name), []).append(name)
    return {item: "+".join(sorted(members[find(names[0])])) for item, names in uses.items() if names}


def pytest_collection_modifyitems(config, items) -> None:
    """Mark every test that needs a trained run `slow`, so `pytest -m "not slow"` (the development subset,
    docs/install.md) trains nothing in-process; put the tests that share runs into one pytest-xdist group each;
    and order the work longest first (the groups by their runs' training time, then the other slow tests), so
    that the longest group starts at once and the short tests fill the other workers around it."""
    groups = _run_groups(items)
    for item, group in groups.items():
        item.add_marker(pytest.mark.slow)
        item.add_marker(pytest.mark.xdist_group(group))

    def group_seconds(group: str) -> int:
        return sum(RUN_SECONDS.get(name, 20) for name in group.split("+"))

    def order(indexed):
        index, item = indexed
        if item in groups:
            return (0, -group_seconds(groups[item]), groups[item], index)
        return (1 if item.get_closest_marker("slow") else 2, 0, "", index)

    items[:] = [item for _, item in sorted(enumerate(items), key=order)]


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


# ----------------------------------------------------------------------------------------------------------------
# Trained runs (tests/runs.py: the recipes), each trained once per session, in-process


@pytest.fixture(scope="session")
def semantic_run(tmp_path_factory) -> Path:
    """config.yml of the demo-size joint run (runs.SEMANTIC on the demo scene at 112x84, oracle cache)."""
    import runs

    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
    from ilov3splat_ns.synthetic.scene import generate_scene

    root = tmp_path_factory.mktemp("semantic_run")
    scene = generate_scene(runs.SEMANTIC_SCENE, root / "scene")
    build_oracle_cache(OracleCacheConfig(data=scene))
    return runs.train(runs.trainer_config(runs.SEMANTIC, scene, root, experiment="s"))


@pytest.fixture(scope="session")
def open_backdrop_run(tmp_path_factory) -> dict:
    """runs.OPEN_BACKDROP trained, then ns-eval: {"eval": ns-eval's results, "config": config.yml}."""
    import runs

    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
    from ilov3splat_ns.synthetic.scene import generate_scene

    root = tmp_path_factory.mktemp("open_run")
    scene = generate_scene(runs.OPEN_BACKDROP_SCENE, root / "scene")
    build_oracle_cache(OracleCacheConfig(data=scene))
    config = runs.train(runs.trainer_config(runs.OPEN_BACKDROP, scene, root, experiment="o"))
    return {"eval": runs.ns_eval(config, root / "eval.json"), "config": config}


@pytest.fixture(scope="session")
def tiny_run(small_scene: Path, tmp_path_factory) -> SimpleNamespace:
    """runs.TINY on `small_scene` exported in the LERF-OVS layout (every frame labelled): config (config.yml),
    scene (its folder), labels (its label folder), stems (the labelled frames)."""
    import runs
    from scene_layouts import export_lerf_layout

    root = tmp_path_factory.mktemp("tiny_run")
    stems = [f"frame_{i:05d}" for i in range(runs.SMALL_SCENE.num_views)]  # train and eval views alike
    scene, labels = export_lerf_layout(small_scene, root, runs.TINY_LERF_NAME, stems)
    config = runs.train(runs.trainer_config(runs.TINY, scene, root / "out", experiment="tiny"))
    return SimpleNamespace(config=config, scene=scene, labels=labels, stems=stems)


@pytest.fixture(scope="session")
def tiny_rgb_run(small_scene: Path, tmp_path_factory) -> Path:
    """config.yml of runs.TINY_RGB (no semantic heads) on `small_scene`."""
    import runs

    root = tmp_path_factory.mktemp("tiny_rgb_run")
    return runs.train(runs.trainer_config(runs.TINY_RGB, small_scene, root, experiment="rgb"))


@pytest.fixture(scope="session")
def tiny_scannet_run(small_scene: Path, tmp_path_factory) -> SimpleNamespace:
    """runs.TINY_SCANNET on `small_scene` exported in the ScanNet layout: config (config.yml), scene (its folder),
    expected (the GT instance id of each mesh vertex; scene_layouts.export_scannet_layout)."""
    import runs
    from nerfstudio.data.dataparsers.scannet_dataparser import ScanNetDataParserConfig
    from scene_layouts import export_scannet_layout

    root = tmp_path_factory.mktemp("tiny_scannet_run")
    scene, expected = export_scannet_layout(small_scene, root)
    dataparser = ScanNetDataParserConfig(ply_file_path=scene / f"{scene.name}_vh_clean_2.ply")
    config = runs.train(runs.trainer_config(runs.TINY_SCANNET, scene, root / "out", dataparser, experiment="e"))
    return SimpleNamespace(config=config, scene=scene, expected=expected)


@pytest.fixture(scope="session")
def lift_rgb_run(tmp_path_factory) -> Path:
    """config.yml of runs.LIFT_RGB: an RGB-only run on the demo scene at 112x84 with its oracle cache (for
    ilov3splat-lift)."""
    import runs

    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
    from ilov3splat_ns.synthetic.scene import generate_scene

    root = tmp_path_factory.mktemp("lift_rgb_run")
    scene = generate_scene(runs.SEMANTIC_SCENE, root / "scene")
    build_oracle_cache(OracleCacheConfig(data=scene))
    return runs.train(runs.trainer_config(runs.LIFT_RGB, scene, root, experiment="l"))
