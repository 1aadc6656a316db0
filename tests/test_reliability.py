"""Reliability suite: bad data and faults, as a hostile but realistic user meets them.

Every case runs a console script's entry point in-process (one ns-train subprocess in all: a scene check) and
asserts the exit code, that a failure is ONE line `error: ...` naming the file or flag with no traceback, and that
no good file changed (SHA-256 of every file before and after). Scenes are 12 views of 32x24 with a 16-d oracle
cache; the trained run is a copy of the session's tiny run (tests/runs.py); operating-system faults (read-only mount, full disk, permission denied) are
injected where the tests run as root, which no permission bit stops.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections import namedtuple
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Dict, Sequence, Tuple

import numpy as np
import pytest
from PIL import Image

import ilov3splat_ns.utils.io as io_module
from ilov3splat_ns import query_cli
from ilov3splat_ns.clustering.saved import load_clustering
from ilov3splat_ns.evaluation import cli as evaluation_cli
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.ground_truth import load_ground_truth, save_gt_points
from ilov3splat_ns.preprocess import oracle as oracle_module
from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene
from ilov3splat_ns.trained_run import TrainedRun
from ilov3splat_ns.utils.cli import one_line_errors
from ilov3splat_ns.utils.io import atomic_write_text

ORACLE_FLAGS = ["--clip-dim", "16", "--dino-dim", "4", "--pyramid-scales", "0.1", "0.3"]
ORACLE_FLAGS += ["--pyramid-grid-long-side", "8", "--dino-long-side", "8"]


# --------------------------------------------------------------------------------------------------------------
# Helpers


def tree_hashes(*folders: Path) -> Dict[str, str]:
    """SHA-256 of every file under the folders (what "nothing good was changed" compares)."""
    hashes = {}
    for folder in folders:
        for path in sorted(Path(folder).rglob("*")):
            if path.is_file():
                hashes[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return hashes


def call(entry: Callable[[], None], argv: Sequence[str], monkeypatch, capsys) -> Tuple[int, str, str]:
    """Run a console script's entry point in-process with argv; (exit code, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["prog", *map(str, argv)])
    code = 0
    try:
        entry()
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def call_guarded(function: Callable[[], object], capsys) -> Tuple[int, str]:
    """Run code that nerfstudio's CLIs call (data manager setup) inside the same boundary; (exit code, stderr)."""
    code = 0
    try:
        with one_line_errors():
            function()
    except SystemExit as exit_:
        code = int(exit_.code)
    return code, capsys.readouterr().err


def assert_one_line_error(code: int, err: str, *names: str) -> str:
    """Exit 2, no traceback, exactly one `error:` line, naming every given file or flag."""
    assert code == 2, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err
    for name in names:
        assert str(name) in errors[0], errors[0]
    return errors[0]


def oracle(scene: Path, monkeypatch, capsys, *extra: str) -> Tuple[int, str, str]:
    return call(oracle_module.entrypoint, ["--data", str(scene), *ORACLE_FLAGS, *extra], monkeypatch, capsys)


def failing_writes(monkeypatch, folder: Path, error: int) -> None:
    """Every atomic write (and the up-front write check) under `folder` fails with `error` (as on a read-only
    mount, a full disk or a folder without write permission)."""
    real = tempfile.mkstemp
    folder = Path(folder).resolve()

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and Path(dir).resolve().is_relative_to(folder):
            raise OSError(error, os.strerror(error), str(dir))
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(io_module.tempfile, "mkstemp", mkstemp)


def make_scene(root: Path, seed: int = 3, num_views: int = 12) -> Path:
    return generate_scene(SyntheticSceneConfig(seed=seed, num_views=num_views, width=32, height=24), root)


def small_oracle(scene: Path, **overrides) -> SemanticCache:
    settings = dict(clip_dim=16, dino_dim=4, pyramid_scales=(0.1, 0.3), pyramid_grid_long_side=8, dino_long_side=8)
    settings.update(overrides)
    return build_oracle_cache(OracleCacheConfig(data=scene, **settings))


@pytest.fixture(scope="module")
def base_scene(tmp_path_factory) -> Path:
    """12-view 32x24 scene with a small oracle cache (never modified: tests copy it)."""
    scene = make_scene(tmp_path_factory.mktemp("reliability") / "scene")
    small_oracle(scene)
    return scene


@pytest.fixture
def scene(base_scene, tmp_path) -> Path:
    return Path(shutil.copytree(base_scene, tmp_path / "scene"))


@pytest.fixture(scope="module")
def preprocessed(base_scene, tmp_path_factory) -> Path:
    """The scene with an ilov3splat-preprocess cache (tiny random-weight models) instead of the oracle's."""
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess.cli import preprocess_scene

    scene = Path(shutil.copytree(base_scene, tmp_path_factory.mktemp("pre") / "scene"))
    shutil.rmtree(scene / "ilov3splat_cache")
    preprocess_scene(tiny_config(scene, pyramid_num_scales=2, dino_pca_views=3))
    return scene


def datamanager(scene: Path):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from ilov3splat_ns.data.datamanager import Ilov3SplatDataManagerConfig

    config = Ilov3SplatDataManagerConfig(
        dataparser=NerfstudioDataParserConfig(data=scene, downscale_factor=1), cache_images="gpu"
    )
    return config.setup(device="cpu", test_mode="val")


# --------------------------------------------------------------------------------------------------------------
# 1. Producers never destroy another producer's data


def test_oracle_refuses_a_preprocess_cache(preprocessed, monkeypatch, capsys):
    before = tree_hashes(preprocessed)
    code, _, err = oracle(preprocessed, monkeypatch, capsys)
    line = assert_one_line_error(code, err, preprocessed / "ilov3splat_cache", "ilov3splat-preprocess", "--overwrite")
    assert "--cache-dir-name" in line
    assert tree_hashes(preprocessed) == before


def test_oracle_overwrite_replaces_every_preprocess_file(preprocessed, tmp_path, monkeypatch, capsys):
    scene = Path(shutil.copytree(preprocessed, tmp_path / "scene"))
    old = {p.relative_to(scene) for p in (scene / "ilov3splat_cache").rglob("*") if p.is_file()}
    assert any(p.name == "_pca.npz" for p in old)
    code, out, err = oracle(scene, monkeypatch, capsys, "--overwrite", "--no-dino")
    assert code == 0, err
    cache = SemanticCache.open(scene)
    assert cache.producer == "oracle" and set(cache.stages) == {"masks", "clip", "pyramid"}
    assert not (scene / "ilov3splat_cache" / "dino").exists()  # the old producer's stage is gone, PCA included
    for record in (scene / "ilov3splat_cache").glob("*/_stage.json"):
        assert json.loads(record.read_text())["producer"] == "oracle"


def test_preprocess_refuses_an_oracle_cache(scene, monkeypatch, capsys):
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess.cli import preprocess_scene

    before = tree_hashes(scene)
    code, err = call_guarded(lambda: preprocess_scene(tiny_config(scene)), capsys)
    assert_one_line_error(code, err, scene / "ilov3splat_cache", "ilov3splat-oracle-cache", "--overwrite")
    assert tree_hashes(scene) == before


def test_oracle_refuses_an_unfinished_preprocess_cache(preprocessed, tmp_path, monkeypatch, capsys):
    scene = Path(shutil.copytree(preprocessed, tmp_path / "scene"))
    (scene / "ilov3splat_cache" / "manifest.json").unlink()  # an interrupted build: hours of SAM kept on disk
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys)
    line = assert_one_line_error(code, err, "unfinished cache", "ilov3splat-preprocess")
    assert "--overwrite" in line and tree_hashes(scene) == before


def test_finished_cache_of_other_settings_is_kept(scene, monkeypatch, capsys):
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--seed", "5")
    line = assert_one_line_error(code, err, scene / "ilov3splat_cache", "other settings", "--overwrite")
    assert "clip" in line
    assert tree_hashes(scene) == before


def test_overwrite_with_fewer_stages_removes_the_stale_stage(scene, monkeypatch, capsys):
    code, _, err = oracle(scene, monkeypatch, capsys, "--seed", "5", "--no-pyramid", "--overwrite")
    assert code == 0, err
    assert not (scene / "ilov3splat_cache" / "pyramid").exists()
    assert SemanticCache.open(scene).text_encoder.setting("seed") == 5


def test_same_settings_rerun_changes_nothing(scene, monkeypatch, capsys):
    before = tree_hashes(scene / "ilov3splat_cache")
    code, out, err = oracle(scene, monkeypatch, capsys)
    assert code == 0, err
    assert tree_hashes(scene / "ilov3splat_cache") == before  # same inputs, same bytes


def test_cache_dir_that_is_not_a_cache_is_never_touched(scene, monkeypatch, capsys):
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--cache-dir-name", "images", "--overwrite")
    assert_one_line_error(code, err, scene / "images", "not a semantic cache", "--cache-dir-name")
    assert tree_hashes(scene) == before


def test_cache_dir_that_is_a_file(scene, monkeypatch, capsys):
    (scene / "ilov3splat_cache_file").write_text("x")
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--cache-dir-name", "ilov3splat_cache_file")
    assert_one_line_error(code, err, scene / "ilov3splat_cache_file")
    assert tree_hashes(scene) == before


# --------------------------------------------------------------------------------------------------------------
# 2. Values checked, not only headers


def _poison(path: Path, value: float) -> None:
    array = np.load(path)
    array.reshape(-1)[0] = value
    np.save(path, array)


@pytest.mark.parametrize(("stage", "value"), [("clip", np.nan), ("pyramid", np.inf), ("dino", -np.inf)])
def test_non_finite_cache_values_are_refused(scene, stage, value, capsys):
    path = scene / "ilov3splat_cache" / stage / "frame_00004.npy"
    _poison(path, value)
    before = tree_hashes(scene)
    code, err = call_guarded(lambda: datamanager(scene), capsys)
    assert_one_line_error(code, err, path, "frame_00004", "non-finite", "ilov3splat-oracle-cache")
    assert tree_hashes(scene) == before


def test_cache_copied_from_another_scene_is_refused(scene, tmp_path, capsys):
    other = make_scene(tmp_path / "other", seed=8)  # same frame names and sizes, other images
    shutil.copytree(scene / "ilov3splat_cache", other / "ilov3splat_cache")
    before = tree_hashes(other)
    code, err = call_guarded(lambda: datamanager(other), capsys)
    line = assert_one_line_error(code, err, other / "ilov3splat_cache" / "manifest.json", "other images")
    assert "--overwrite" in line and tree_hashes(other) == before


def test_cache_of_this_scene_is_accepted(scene):
    manager = datamanager(scene)
    assert manager.semantic_source.producer == "oracle" and len(manager.train_dataset) == 11


def test_producer_refuses_a_cache_of_other_images(scene, tmp_path, monkeypatch, capsys):
    other = make_scene(tmp_path / "other", seed=8)
    shutil.copytree(scene / "ilov3splat_cache", other / "ilov3splat_cache")
    before = tree_hashes(other)
    code, _, err = oracle(other, monkeypatch, capsys)
    assert_one_line_error(code, err, "built for other images", "--overwrite")
    assert tree_hashes(other) == before


@pytest.mark.parametrize(
    ("flags", "flag"),
    [
        (["--dino-position-weight", "nan"], "--dino-position-weight"),
        (["--pyramid-scales", "0.1", "inf"], "--pyramid-scales"),
        (["--dino-position-weight", "-1"], "--dino-position-weight"),
    ],
)
def test_oracle_numeric_options(scene, flags, flag, monkeypatch, capsys):
    before = tree_hashes(scene)
    code, _, err = call(oracle_module.entrypoint, ["--data", scene, *flags], monkeypatch, capsys)
    assert_one_line_error(code, err, flag)
    assert tree_hashes(scene) == before


@pytest.mark.parametrize(
    ("overrides", "flag"),
    [
        ({"sam_box_nms_thresh": 1.5}, "--sam-box-nms-thresh"),
        ({"pyramid_min_scale": float("nan")}, "--pyramid-min-scale"),
        ({"mask_nms_iou_thresh": float("inf")}, "--mask-nms-iou-thresh"),
    ],
)
def test_preprocess_numeric_options(preprocessed, overrides, flag, capsys):
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess.cli import preprocess_scene

    before = tree_hashes(preprocessed)
    code, err = call_guarded(lambda: preprocess_scene(tiny_config(preprocessed, **overrides)), capsys)
    assert_one_line_error(code, err, flag)
    assert tree_hashes(preprocessed) == before


def test_plain_instances_json_is_read(scene, monkeypatch, capsys):
    plain = {"1": "red ball", "2": "blue box", "3": "green cylinder", "4": "red ball", "5": "yellow cone"}
    (scene / "instances.json").write_text(json.dumps(plain))
    gt = load_ground_truth(scene)
    assert gt.categories == ["red ball", "blue box", "green cylinder", "yellow cone"]
    assert gt.instance_categories == {
        1: "red ball",
        2: "blue box",
        3: "green cylinder",
        4: "red ball",
        5: "yellow cone",
    }
    before = tree_hashes(scene / "ilov3splat_cache")
    code, _, err = oracle(scene, monkeypatch, capsys)  # same categories: the same cache, bitwise
    assert code == 0, err
    assert tree_hashes(scene / "ilov3splat_cache") == before


def test_instances_json_with_a_bad_plain_id(scene, monkeypatch, capsys):
    (scene / "instances.json").write_text(json.dumps({"1": "red ball", "zero": "table"}))
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys)
    assert_one_line_error(code, err, scene / "instances.json", "'zero'")
    assert tree_hashes(scene) == before


def test_instance_map_id_not_in_instances_json(scene, monkeypatch, capsys):
    path = scene / "instances" / "frame_00002.png"
    ids = np.asarray(Image.open(path)).astype(np.uint16)
    ids[0, 0] = 42
    Image.fromarray(ids).save(path)
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--overwrite")
    assert_one_line_error(code, err, path, "[42]", "instances.json")
    assert tree_hashes(scene) == before


# --------------------------------------------------------------------------------------------------------------
# Demo


def test_demo_refuses_another_seed_over_an_existing_output(tmp_path, monkeypatch, capsys):
    from ilov3splat_ns import demo

    out = tmp_path / "demo"
    make_scene(out / "scene", seed=0)
    before = tree_hashes(out)
    code, _, err = call(demo.entrypoint, ["--output-dir", out, "--seed", "5"], monkeypatch, capsys)
    assert_one_line_error(code, err, "--seed 5", "seed 0", "--overwrite")
    assert tree_hashes(out) == before


@pytest.mark.parametrize(("flags", "flag"), [(["--max-num-iterations", "0"], "--max-num-iterations"),
                                             (["--semantic-start-step", "-3"], "--semantic-start-step")])  # fmt: skip
def test_demo_numeric_options(tmp_path, flags, flag, monkeypatch, capsys):
    from ilov3splat_ns import demo

    code, _, err = call(demo.entrypoint, ["--output-dir", tmp_path / "demo", *flags], monkeypatch, capsys)
    assert_one_line_error(code, err, flag)
    assert not (tmp_path / "demo").exists()


def test_demo_output_dir_is_a_file(tmp_path, monkeypatch, capsys):
    from ilov3splat_ns import demo

    (tmp_path / "demo").write_text("mine")
    code, _, err = call(demo.entrypoint, ["--output-dir", tmp_path / "demo"], monkeypatch, capsys)
    assert_one_line_error(code, err, tmp_path / "demo", "not a folder")
    assert (tmp_path / "demo").read_text() == "mine"


# --------------------------------------------------------------------------------------------------------------
# 4. OS errors are messages, up front where they can be checked


def test_full_disk_is_found_before_the_work(scene, monkeypatch, capsys):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(io_module.shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 1000, 1000))
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--cache-dir-name", "new_cache")
    line = assert_one_line_error(code, err, scene / "new_cache", "disk is full")
    assert "MiB needed" in line
    assert tree_hashes(scene) == before and not (scene / "new_cache").exists()


@pytest.mark.parametrize(
    ("error", "meaning"),
    [(errno.EROFS, "read-only"), (errno.EACCES, "permission denied"), (errno.ENOSPC, "disk is full")],
)
def test_unwritable_scene_folder_before_the_work(scene, error, meaning, monkeypatch, capsys):
    failing_writes(monkeypatch, scene, error)
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--cache-dir-name", "new_cache")
    assert_one_line_error(code, err, str(scene), meaning)
    assert tree_hashes(scene) == before


def test_preprocess_read_only_scene_before_any_model(preprocessed, monkeypatch, capsys):
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess import cli as preprocess_cli

    failing_writes(monkeypatch, preprocessed, errno.EROFS)
    monkeypatch.setattr(preprocess_cli, "_Models", None)  # would fail with a TypeError if it were reached
    before = tree_hashes(preprocessed)
    config = tiny_config(preprocessed, cache_dir_name="other_cache")
    code, err = call_guarded(lambda: preprocess_cli.preprocess_scene(config), capsys)
    assert_one_line_error(code, err, str(preprocessed), "read-only")
    assert tree_hashes(preprocessed) == before


# --------------------------------------------------------------------------------------------------------------
# 5. Scene mistakes checked before nerfstudio parses


def test_ns_train_without_transforms_json_is_one_line(tmp_path, capsys):
    import runs

    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    code = runs.ns_train_console("ilov3splat", "--vis", "tensorboard", "--output-dir", tmp_path / "out",
                                 "nerfstudio-data", "--data", scene)  # fmt: skip
    out, err = capsys.readouterr()
    assert_one_line_error(code, err, scene / "transforms.json", "ns-process-data")
    assert "Traceback" not in out


def _edit_transforms(scene: Path, edit: Callable[[dict], None]) -> None:
    meta = json.loads((scene / "transforms.json").read_text())
    edit(meta)
    (scene / "transforms.json").write_text(json.dumps(meta))


def _missing_image(scene: Path) -> str:
    (scene / "images" / "frame_00003.png").unlink()
    return "images/frame_00003.png"


def _resized_image(scene: Path) -> str:
    path = scene / "images" / "frame_00005.png"
    Image.open(path).convert("RGB").resize((30, 24)).save(path)
    return "30x24"


def _truncated_image(scene: Path) -> str:
    path = scene / "images" / "frame_00001.png"
    path.write_bytes(path.read_bytes()[:60])
    return "images/frame_00001.png"


def _too_few_frames(scene: Path) -> str:
    _edit_transforms(scene, lambda meta: meta.update(frames=meta["frames"][:9]))
    return "--eval-mode fraction"


def _bad_json(scene: Path) -> str:
    (scene / "transforms.json").write_text('{"frames": [')
    return "not valid JSON"


def _bad_pose(scene: Path) -> str:
    _edit_transforms(scene, lambda meta: meta["frames"][2].update(transform_matrix=[[1, 0, 0]]))
    return "transform_matrix"


def _no_frames(scene: Path) -> str:
    _edit_transforms(scene, lambda meta: meta.update(frames=[]))
    return "'frames'"


def _missing_mask(scene: Path) -> str:
    _edit_transforms(scene, lambda meta: meta["frames"][0].update(mask_path="masks/frame_00000.png"))
    return "masks/frame_00000.png"


def _no_transforms(scene: Path) -> str:
    (scene / "transforms.json").unlink()
    return "transforms.json"


@pytest.mark.parametrize(
    "damage",
    [_missing_image, _resized_image, _truncated_image, _too_few_frames, _bad_json, _bad_pose, _no_frames,
     _missing_mask, _no_transforms],
)  # fmt: skip
def test_scene_mistakes_are_one_line_before_nerfstudio(scene, damage, capsys):
    expected = damage(scene)
    before = tree_hashes(scene)
    code, err = call_guarded(lambda: datamanager(scene), capsys)
    assert_one_line_error(code, err, expected)
    assert tree_hashes(scene) == before


def test_split_rules_match_nerfstudio():
    from nerfstudio.data.utils.dataparsers_utils import get_train_eval_split_fraction, get_train_eval_split_interval

    from ilov3splat_ns.data.scene_check import _split_sizes

    names = [f"images/frame_{i:05d}.png" for i in range(13)]
    for count in (1, 9, 10, 13):
        train, evaluation = get_train_eval_split_fraction(names[:count], 0.9)
        assert _split_sizes(count, names[:count], "fraction", 0.9, 8) == (len(train), len(evaluation))
        train, evaluation = get_train_eval_split_interval(names[:count], 8)
        assert _split_sizes(count, names[:count], "interval", 0.9, 8) == (len(train), len(evaluation))


# --------------------------------------------------------------------------------------------------------------
# 6. Permissions follow the umask


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_written_files_get_the_umask_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "summary.json", "{}")
        save_gt_points(tmp_path / "gt_points.npz", np.zeros((2, 3)), np.zeros(2))
        scene = make_scene(tmp_path / "scene", num_views=2)
        small_oracle(scene, pyramid=False, dino=False)
    finally:
        os.umask(old)
    expected = 0o666 & ~umask
    files = [tmp_path / "summary.json", tmp_path / "gt_points.npz", scene / "ilov3splat_cache" / "manifest.json",
             scene / "ilov3splat_cache" / "clip" / "frame_00000.npy", scene / "instances.json"]  # fmt: skip
    for path in files:
        assert (path.stat().st_mode & 0o777) == expected, path


# --------------------------------------------------------------------------------------------------------------
# Runs: 3. derived files are disposable, 4. OS errors, 2. GT, 5. paths


@pytest.fixture(scope="module")
def trained(tiny_run, tmp_path_factory):
    """A copy of the session's tiny run (conftest; these tests damage and write into it), opened once in-process."""
    from runs import copy_run

    config = copy_run(tiny_run.config, tmp_path_factory.mktemp("run"))
    return config, TrainedRun.load(config)


@pytest.fixture
def run(trained, monkeypatch):
    """The loaded run, handed to the CLIs in place of a fresh load (which takes many seconds); no clustering kept
    from an earlier test, and none saved beside the checkpoint."""
    config, loaded = trained
    loaded._clusterings.clear()
    path = loaded.clustering_path()
    if path.exists():
        path.unlink()
    loads = []

    def load(cls, config_path):
        loads.append(config_path)
        return loaded

    monkeypatch.setattr(TrainedRun, "load", classmethod(load))
    return SimpleNamespace(config=config, run=loaded, dir=config.parent, loads=loads)


def query(run, monkeypatch, capsys, *argv) -> Tuple[int, str, str]:
    return call(query_cli.query_entrypoint, ["--load-config", run.config, "--masks", "none", *argv], monkeypatch,
                capsys)  # fmt: skip


@pytest.mark.parametrize("damage", [lambda b: b[: len(b) // 2], lambda b: b"\x00garbage" * 10, lambda b: b""])
def test_unreadable_clustering_is_rebuilt_with_a_notice(run, damage, tmp_path, monkeypatch, capsys):
    path = run.run.clustering_path()
    code, _, err = query(run, monkeypatch, capsys, "--output-dir", tmp_path / "q1", "red ball")
    assert code == 0, err
    assert path.is_file()
    path.write_bytes(damage(path.read_bytes()))
    run.run._clusterings.clear()
    before = tree_hashes(run.dir / "nerfstudio_models")
    code, out, err = query(run, monkeypatch, capsys, "--output-dir", tmp_path / "q2", "red ball")
    assert code == 0, err
    assert "Traceback" not in err
    notices = [line for line in err.splitlines() if line.startswith("notice: ")]
    assert len(notices) == 1 and str(path) in notices[0] and "rebuilt" in notices[0]
    assert load_clustering(path).labels.shape == (run.run.num_gaussians,)  # a good file again
    after = tree_hashes(run.dir / "nerfstudio_models")
    assert {k: v for k, v in after.items() if k != str(path)} == {k: v for k, v in before.items() if k != str(path)}


def test_read_only_run_folder_answers_into_the_output_folder(run, tmp_path, monkeypatch, capsys):
    failing_writes(monkeypatch, run.dir, errno.EROFS)
    before = tree_hashes(run.dir)
    code, out, err = query(run, monkeypatch, capsys, "--output-dir", tmp_path / "answers", "red ball")
    assert code == 0, err
    assert "Traceback" not in err and "kept in memory" in err
    assert json.loads((tmp_path / "answers" / "summary.json").read_text())["queries"][0]["query"] == "red ball"
    assert tree_hashes(run.dir) == before


def test_read_only_run_folder_without_output_dir(run, monkeypatch, capsys):
    failing_writes(monkeypatch, run.dir, errno.EROFS)
    before = tree_hashes(run.dir)
    code, _, err = query(run, monkeypatch, capsys, "red ball")
    assert_one_line_error(code, err, run.dir / "queries", "read-only", "--output-dir")
    assert run.loads == []  # refused before the run was loaded or clustered
    assert tree_hashes(run.dir) == before


def test_empty_clustering_answers_no_instances(run, tmp_path, monkeypatch, capsys):
    code, out, err = query(run, monkeypatch, capsys, "--output-dir", tmp_path / "q", "--clustering.min-cluster-size",
                           "1000000", "red ball", "blue box")  # fmt: skip
    assert code == 0, err
    assert out.count("no instances") == 2
    summary = json.loads((tmp_path / "q" / "summary.json").read_text())
    assert summary["num_instances"] == 0 and [q["matched"] for q in summary["queries"]] == [False, False]


@pytest.mark.parametrize("make_path", [lambda tmp: tmp / "afile", lambda tmp: tmp / "afile" / "sub"])
def test_query_output_dir_is_a_file_or_under_one(run, tmp_path, make_path, monkeypatch, capsys):
    (tmp_path / "afile").write_text("keep me")
    code, _, err = query(run, monkeypatch, capsys, "--output-dir", make_path(tmp_path), "red ball")
    assert_one_line_error(code, err, tmp_path / "afile", "not a folder")
    assert run.loads == [] and (tmp_path / "afile").read_text() == "keep me"


def test_disk_full_while_writing_the_summary(run, tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.query import scene_query

    def full(path, text):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(scene_query, "atomic_write_text", full)
    code, _, err = query(run, monkeypatch, capsys, "--output-dir", tmp_path / "q", "red ball")
    assert_one_line_error(code, err, tmp_path / "q" / "summary.json", "disk is full", "--output-dir")


@pytest.mark.parametrize(
    ("flags", "flag"),
    [(["--threshold", "nan"], "--threshold"), (["--min-score", "inf"], "--min-score"),
     (["--threshold", "1.5"], "--threshold"), (["--clustering.spatial-eps-factor", "nan"],
                                               "--clustering.spatial-eps-factor")],
)  # fmt: skip
def test_query_numeric_options(run, flags, flag, monkeypatch, capsys):
    before = tree_hashes(run.dir)
    code, _, err = query(run, monkeypatch, capsys, *flags, "red ball")
    assert_one_line_error(code, err, flag)
    assert run.loads == [] and tree_hashes(run.dir) == before


def test_gt_points_with_an_unlisted_id(run, base_scene, tmp_path, monkeypatch, capsys):
    gt = tmp_path / "gt_points.npz"
    with np.load(base_scene / "gt_points.npz") as data:
        instance = data["instance"].copy()
        instance[:5] = 99  # not in instances.json: would be scored as one more instance
        save_gt_points(gt, data["points"], instance)
    shutil.copy(base_scene / "instances.json", tmp_path / "instances.json")
    before = tree_hashes(tmp_path, run.dir)
    code, _, err = call(evaluation_cli.eval_instances_entrypoint, ["--load-config", run.config, "--gt", gt,
                        "--output-path", tmp_path / "eval.json"], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, gt, "[99]", "instances.json")
    assert tree_hashes(tmp_path, run.dir) == before


def test_eval_instances_iou_threshold(run, tmp_path, monkeypatch, capsys):
    code, _, err = call(evaluation_cli.eval_instances_entrypoint, ["--load-config", run.config, "--iou-threshold", "nan",
                        "--output-path", tmp_path / "eval.json"], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, "--iou-threshold")
    assert run.loads == []


def test_eval_selection_output_under_a_file(run, tmp_path, monkeypatch, capsys):
    (tmp_path / "afile").write_text("keep me")
    code, _, err = call(evaluation_cli.eval_selection_entrypoint, ["--load-config", run.config, "--output-path",
                        tmp_path / "afile" / "sel.json"], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, tmp_path / "afile", "not a folder")
    assert run.loads == [] and (tmp_path / "afile").read_text() == "keep me"


def test_splatfacto_run_is_refused_before_loading(trained, tmp_path, monkeypatch, capsys):
    config, _ = trained
    run_dir = tmp_path / "splatfacto" / "run"
    shutil.copytree(config.parent, run_dir)
    text = (run_dir / "config.yml").read_text().replace("method_name: ilov3splat", "method_name: splatfacto")
    (run_dir / "config.yml").write_text(text)
    import nerfstudio.utils.eval_utils as eval_utils

    monkeypatch.setattr(eval_utils, "eval_setup", None)  # a TypeError if reached: no CUDA or model set-up
    before = tree_hashes(run_dir)
    code, _, err = call(query_cli.query_entrypoint, ["--load-config", run_dir / "config.yml", "--output-dir",
                        tmp_path / "q", "red ball"], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, run_dir / "config.yml", "'splatfacto'", "ns-train ilov3splat")
    assert tree_hashes(run_dir) == before


def test_rgb_only_run_says_so_before_any_text_encoder(trained, tmp_path, monkeypatch, capsys):
    import nerfstudio.utils.eval_utils as eval_utils

    import ilov3splat_ns.trained_run as trained_run

    config, _ = trained
    pipeline = SimpleNamespace(model=SimpleNamespace(has_semantics=False))
    checkpoint = sorted((config.parent / "nerfstudio_models").glob("step-*.ckpt"))[-1]
    monkeypatch.setattr(eval_utils, "eval_setup", lambda *args, **kwargs: (None, pipeline, checkpoint, 0))
    monkeypatch.setattr(trained_run, "build_text_encoder", None)  # CLIP must never be tried
    code, _, err = call(query_cli.query_entrypoint, ["--load-config", config, "--output-dir", tmp_path / "q",
                        "red ball"], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, config, "no semantic heads")


def test_missing_run_config(tmp_path, monkeypatch, capsys):
    code, _, err = call(query_cli.query_entrypoint, ["--load-config", tmp_path / "nope.yml", "red ball"],
                        monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, "--load-config", tmp_path / "nope.yml")
    assert not (tmp_path / "queries").exists()


def _relative_run(trained, tmp_path):
    """The run's config as if trained in tmp/work with relative `--output-dir outputs` and `--data scene`."""
    import yaml

    config_path, loaded = trained
    work = tmp_path / "work"
    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    run_dir = work / "outputs" / config.experiment_name / config.method_name / config.timestamp
    run_dir.mkdir(parents=True)
    shutil.copy(config_path, run_dir / "config.yml")
    os.symlink(loaded.scene_dir, work / "scene")
    config.output_dir = Path("outputs")
    config.pipeline.datamanager.data = None
    config.pipeline.datamanager.dataparser.data = Path("scene")
    return config, run_dir / "config.yml", work


def test_relative_data_resolves_from_another_directory(trained, tmp_path, monkeypatch):
    from ilov3splat_ns.trained_run import resolve_run_paths

    config, config_path, work = _relative_run(trained, tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    resolved = resolve_run_paths(config, config_path)
    assert Path(resolved.pipeline.datamanager.dataparser.data) == (work / "scene").resolve()
    assert Path(resolved.output_dir) == (work / "outputs").resolve()


def test_relative_data_that_exists_nowhere(trained, tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.trained_run import resolve_run_paths

    config, config_path, work = _relative_run(trained, tmp_path)
    (work / "scene").unlink()
    monkeypatch.chdir(tmp_path)
    code, err = call_guarded(lambda: resolve_run_paths(config, config_path), capsys)
    assert_one_line_error(code, err, config_path, "'scene'", "relative")


# --- new paths ---
# Map export and query answers replace only their own folders; copied runs open from their own folder; one writer
# per run folder and children that die with their parent; settings that cannot work; damaged checkpoints and maps;
# full disks name the file; a killed generator leaves no temporary folder.


def assert_kept(before: Dict[str, str], *folders: Path) -> None:
    """Every file hashed in `before` is still there, byte-identical (new files may have been added)."""
    after = tree_hashes(*folders)
    assert {path: after.get(path) for path in before} == before


def _user_folder(root: Path) -> Path:
    """A folder of a user's own files with names an object map or query answers also use."""
    folder = root / "mine"
    (folder / "objects").mkdir(parents=True)
    (folder / "manifest.json").write_text('{"name": "my web app"}')
    (folder / "summary.json").write_text('{"mine": true}')
    (folder / "objects" / "0.ply").write_text("my mesh")
    (folder / "notes.txt").write_text("keep me")
    return folder


def test_export_map_refuses_a_folder_of_other_files(run, tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.object_map import export

    folder = _user_folder(tmp_path)
    before = tree_hashes(folder, run.dir)
    code, _, err = call(export.entrypoint, ["--load-config", run.config, "--output-dir", folder], monkeypatch, capsys)
    assert_one_line_error(code, err, f"--output-dir {folder}", "did not write", "nothing was changed")
    assert run.loads == []  # refused before the run was loaded
    assert tree_hashes(folder, run.dir) == before


def test_export_map_refuses_another_commands_folder_and_replaces_its_own(run, tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.object_map import export

    answers = tmp_path / "answers"
    code, _, err = query(run, monkeypatch, capsys, "--output-dir", answers, "red ball")
    assert code == 0, err
    before = tree_hashes(answers)
    code, _, err = call(export.entrypoint, ["--load-config", run.config, "--output-dir", answers], monkeypatch, capsys)
    assert_one_line_error(code, err, str(answers), "ilov3splat-query")
    assert tree_hashes(answers) == before
    mapped = tmp_path / "map"
    argv = ["--load-config", run.config, "--output-dir", mapped, "--max-views", "2", "--no-object-plys"]
    assert call(export.entrypoint, argv, monkeypatch, capsys)[0] == 0
    (mapped / "objects").mkdir(exist_ok=True)
    (mapped / "objects" / "99.ply").write_text("an earlier map's object")
    code, _, err = call(export.entrypoint, argv, monkeypatch, capsys)  # its own map: replaced, stale PLYs gone
    assert code == 0 and "error" not in err, err
    assert not (mapped / "objects" / "99.ply").exists() and (mapped / "manifest.json").is_file()


def test_query_refuses_an_output_folder_of_other_files(run, tmp_path, monkeypatch, capsys):
    folder = _user_folder(tmp_path)
    before = tree_hashes(folder, run.dir)
    code, _, err = query(run, monkeypatch, capsys, "--output-dir", folder, "red ball")
    assert_one_line_error(code, err, f"--output-dir {folder}", "ilov3splat-query did not write")
    assert run.loads == [] and tree_hashes(folder, run.dir) == before


def test_eval_selection_masks_dir_of_other_files(run, tmp_path, monkeypatch, capsys):
    folder = _user_folder(tmp_path)
    before = tree_hashes(folder, run.dir)
    code, _, err = call(evaluation_cli.eval_selection_entrypoint, ["--load-config", run.config, "--output-path",
                        tmp_path / "sel.json", "--masks-dir", folder], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, f"--masks-dir {folder}", "did not write")
    assert run.loads == [] and tree_hashes(folder, run.dir) == before


def _checkpoint(run_dir: Path) -> Path:
    """The run's (last) checkpoint file."""
    return sorted((run_dir / "nerfstudio_models").glob("step-*.ckpt"))[-1]


def _copy_run(trained, destination: Path, record_here: bool = False) -> Path:
    """The trained run copied to `destination` (config.yml's record still names the original, unless
    `record_here`: then it is rewritten as if trained at the copy's place); returns the copy's config.yml."""
    import yaml

    config_path, _ = trained
    shutil.copytree(config_path.parent, destination, ignore=shutil.ignore_patterns("*.instances.npz", "queries"))
    if record_here:
        config = yaml.load((destination / "config.yml").read_text(), Loader=yaml.Loader)
        config.output_dir = destination.parents[2]
        config.experiment_name, config.timestamp = destination.parent.parent.name, destination.name
        (destination / "config.yml").write_text(yaml.dump(config))
    return destination / "config.yml"


def test_copied_run_under_a_new_name_loads_its_own_checkpoint(trained, tmp_path, monkeypatch, capsys):
    copy = _copy_run(trained, tmp_path / "archive" / "my run").parent
    # The copy's checkpoint under another step: loading the original's would show in the summary.
    _checkpoint(copy).rename(copy / "nerfstudio_models" / "step-000000042.ckpt")
    before = tree_hashes(copy, trained[0].parent / "nerfstudio_models")
    code, _, err = call(query_cli.query_entrypoint, ["--load-config", copy / "config.yml", "--masks", "none",
                        "--output-dir", tmp_path / "q", "red ball"], monkeypatch, capsys)  # fmt: skip
    assert code == 0, err
    notices = [line for line in err.splitlines() if line.startswith("notice: ")]
    assert len(notices) == 1 and str(copy / "config.yml") in notices[0] and "saved as" in notices[0], err
    summary = json.loads((tmp_path / "q" / "summary.json").read_text())
    assert summary["checkpoint"] == str((copy / "nerfstudio_models" / "step-000000042.ckpt").resolve())
    assert_kept(before, copy, trained[0].parent / "nerfstudio_models")


@pytest.mark.parametrize("field", ["experiment_name", "timestamp"])
def test_relative_data_named_like_the_runs_own_folders(trained, tmp_path, field, monkeypatch, capsys):
    from ilov3splat_ns.trained_run import resolve_run_paths

    config, config_path, work = _relative_run(trained, tmp_path)
    name = getattr(config, field)
    config.output_dir = work / "outputs"  # trained with an absolute --output-dir: where training ran is unknown
    os.symlink(trained[1].scene_dir, work / name)
    config.pipeline.datamanager.dataparser.data = Path(name)
    monkeypatch.chdir(work)
    before = tree_hashes(work / "outputs")
    code, err = call_guarded(lambda: resolve_run_paths(config, config_path), capsys)
    assert code == 0 and "error:" not in err, err
    assert Path(config.pipeline.datamanager.dataparser.data) == trained[1].scene_dir.resolve()
    assert tree_hashes(work / "outputs") == before


def _ns_eval_pipeline(config_path: Path, monkeypatch, capsys) -> Tuple[int, str]:
    """Set up the plugin's pipeline as `ns-eval --load-config config_path` does (up to its first check)."""
    from ilov3splat_ns.evaluation.pipeline import Ilov3SplatPipeline

    monkeypatch.setattr(sys, "argv", ["/usr/local/bin/ns-eval", "--load-config", str(config_path)])
    code = 0
    try:
        Ilov3SplatPipeline(None, "cpu", test_mode="test")  # a TypeError past the checks: the config is None
    except SystemExit as exit_:
        code = int(exit_.code)
    return code, capsys.readouterr().err


def test_ns_eval_on_a_copied_run_is_one_line(trained, tmp_path, monkeypatch, capsys):
    config_path = _copy_run(trained, tmp_path / "out" / "rel" / "ilov3splat" / "copy")
    before = tree_hashes(tmp_path, trained[0].parent / "nerfstudio_models")
    code, err = _ns_eval_pipeline(config_path, monkeypatch, capsys)
    line = assert_one_line_error(code, err, config_path, trained[0].parent / "nerfstudio_models", "another run's")
    assert "experiment_name" in line
    assert tree_hashes(tmp_path, trained[0].parent / "nerfstudio_models") == before


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _zero_middle(path: Path) -> None:
    """4 KiB zeroed from the first non-zero byte past the middle (a checkpoint holds long runs of zeros already)."""
    data = bytearray(path.read_bytes())
    start = len(data) // 2 + next(i for i, byte in enumerate(data[len(data) // 2 :]) if byte)
    data[start : start + 4096] = bytes(len(data[start : start + 4096]))
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", [_truncate, _zero_middle])
@pytest.mark.parametrize("command", ["query", "export"])
def test_damaged_checkpoint_is_one_line(trained, tmp_path, damage, command, monkeypatch, capsys):
    from ilov3splat_ns.object_map import export

    config_path = _copy_run(trained, tmp_path / "out" / "rel" / "ilov3splat" / "run", record_here=True)
    checkpoint = _checkpoint(config_path.parent)
    damage(checkpoint)
    before = tree_hashes(config_path.parent)
    entry, out = (query_cli.query_entrypoint, "q") if command == "query" else (export.entrypoint, "map")
    code, _, err = call(entry, ["--load-config", config_path, "--output-dir", tmp_path / out, *(["red ball"]
                        if command == "query" else [])], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, checkpoint, "truncated or damaged", "previous step-*.ckpt")
    assert tree_hashes(config_path.parent) == before


def test_ns_eval_on_a_damaged_checkpoint_is_one_line(trained, tmp_path, monkeypatch, capsys):
    config_path = _copy_run(trained, tmp_path / "out" / "rel" / "ilov3splat" / "run", record_here=True)
    checkpoint = _checkpoint(config_path.parent)
    _zero_middle(checkpoint)
    before = tree_hashes(tmp_path)
    code, err = _ns_eval_pipeline(config_path, monkeypatch, capsys)
    assert_one_line_error(code, err, checkpoint, "truncated or damaged")
    assert tree_hashes(tmp_path) == before


def _small_map(folder: Path) -> Path:
    from object_maps import DIM, write_map

    write_map(folder, np.eye(DIM, dtype=np.float32)[:2])
    return folder


def _poison_embeddings(folder: Path) -> None:
    with np.load(folder / "objects.npz") as data:
        arrays = {name: np.array(data[name]) for name in data.files}
    arrays["embeddings"][1, 3] = np.nan
    with open(folder / "objects.npz", "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize(
    ("damage", "expected"),
    [(_truncate, "unreadable"), (_zero_middle, "unreadable"), (_poison_embeddings, "non-finite embeddings")],
)
def test_damaged_map_arrays_are_one_line(tmp_path, damage, expected, monkeypatch, capsys):
    folder = _small_map(tmp_path / "map")
    if damage is _poison_embeddings:
        damage(folder)
    else:
        damage(folder / "objects.npz")
    before = tree_hashes(tmp_path)
    code, _, err = call(query_cli.query_entrypoint, ["--map", folder, "red mug"], monkeypatch, capsys)
    assert_one_line_error(code, err, folder / "objects.npz", expected, "re-export")
    assert tree_hashes(tmp_path) == before and not (folder / "queries").exists()


def _enospc_on_fsync_of(monkeypatch, name: str) -> None:
    """fsync of a temporary file of `name` fails as on a full disk: ENOSPC without a path, as write() reports it."""
    real = os.fsync

    def fsync(fd):
        if f".{name}." in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(io_module.os, "fsync", fsync)


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_full_disk_while_writing_query_outputs_names_the_file(run, tmp_path, monkeypatch, capsys):
    out = tmp_path / "q"
    _enospc_on_fsync_of(monkeypatch, "summary.json")
    before = tree_hashes(run.dir)
    code, _, err = query(run, monkeypatch, capsys, "--output-dir", out, "red ball")
    line = assert_one_line_error(code, err, out / "summary.json", "No space left on device", "disk is full")
    assert "(no path)" not in line
    assert not list(out.glob(".summary.json.*"))  # no temporary file left
    assert_kept(before, run.dir)  # (the clustering is saved beside the checkpoint: a new file)


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_full_disk_while_writing_the_map_names_the_file(run, tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.object_map import export

    folder = tmp_path / "map"
    _enospc_on_fsync_of(monkeypatch, "objects.json")
    before = tree_hashes(run.dir)
    code, _, err = call(export.entrypoint, ["--load-config", run.config, "--output-dir", folder, "--max-views", "2"],
                        monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(code, err, folder / "objects.json", "disk is full")
    assert not (folder / "manifest.json").exists() and not list(folder.glob(".objects.json.*"))  # never complete
    assert_kept(before, run.dir)


def test_benchmark_iterations_below_the_semantic_start_step(tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.evaluation import benchmark

    (tmp_path / "data").mkdir()
    before = tree_hashes(tmp_path)
    code, _, err = call(benchmark.entrypoint, ["--suite", "synthetic", "--iterations", "150", "--data-root",
                        tmp_path / "data", "--output-dir", tmp_path / "out"], monkeypatch, capsys)  # fmt: skip
    assert_one_line_error(
        code, err, "--iterations 150", "--pipeline.model.semantic-start-step 200", "start < iterations"
    )
    assert tree_hashes(tmp_path) == before and not (tmp_path / "out").exists()


def _lock_holder(folder: Path) -> subprocess.Popen:
    """Another process holding FOLDER's run lock until its stdin closes (returns once the lock is held)."""
    code = ("import sys\nfrom ilov3splat_ns.utils.run_lock import RunFolderLock\n"
            "lock = RunFolderLock(sys.argv[1], 'ns-train').acquire()\nprint('locked', flush=True)\nsys.stdin.read()\n")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    assert holder.stdout.readline().strip() == "locked"
    return holder


def _release(holder: subprocess.Popen) -> None:
    holder.stdin.close()
    assert holder.wait(timeout=60) == 0


def test_second_benchmark_on_a_live_scene_folder_is_one_line(tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.evaluation import benchmark

    scene_folder = tmp_path / "out" / "synthetic" / "demo"
    holder = _lock_holder(scene_folder)
    try:
        before = tree_hashes(tmp_path)
        code, _, err = call(benchmark.entrypoint, ["--suite", "synthetic", "--scenes", "demo", "--data-root",
                            tmp_path / "data", "--output-dir", tmp_path / "out"], monkeypatch, capsys)  # fmt: skip
        assert_one_line_error(code, err, scene_folder, f"pid {holder.pid}", "another process is writing")
        assert tree_hashes(tmp_path) == before and not (tmp_path / "data").exists()  # nothing generated
    finally:
        _release(holder)


def test_ns_train_on_a_run_folder_another_writer_holds(tmp_path, capsys):
    from nerfstudio.engine.callbacks import TrainingCallbackAttributes

    from ilov3splat_ns.evaluation.pipeline import Ilov3SplatPipeline

    run_dir = tmp_path / "out" / "rel" / "ilov3splat" / "run"
    holder = _lock_holder(run_dir)
    pipeline = Ilov3SplatPipeline.__new__(Ilov3SplatPipeline)  # training set-up: the trainer's callbacks
    attributes = TrainingCallbackAttributes(None, None, pipeline, SimpleNamespace(base_dir=run_dir))
    try:
        before = tree_hashes(tmp_path)
        code, err = call_guarded(lambda: pipeline.get_training_callbacks(attributes), capsys)
        assert_one_line_error(code, err, run_dir, f"pid {holder.pid}, ns-train")
        assert tree_hashes(tmp_path) == before
    finally:
        _release(holder)
    holder = _lock_holder(run_dir)  # a writer that was killed leaves no stale lock
    holder.kill()
    holder.wait()
    from ilov3splat_ns.utils.run_lock import RunFolderLock

    with RunFolderLock(run_dir, "test"):
        pass


_PARENT = """
import sys
from ilov3splat_ns.utils.processes import children_end_with_this_process, run_child
child = [sys.executable, "-c", "import os, sys; print(os.getpid(), flush=True); sys.stdin.read()"]
with children_end_with_this_process():
    run_child(child)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize(("signum", "status"), [(9, -9), (15, 143)])  # kill -9 (the kernel), kill (the handler)
def test_a_killed_runner_leaves_no_child_running(signum, status):
    import select

    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert parent.stdout.readline().strip().isdigit()  # the child runs (it blocks on the shared stdin)
        os.kill(parent.pid, signum)
        assert parent.wait(timeout=60) == status
        # The child holds the stdout pipe open for as long as it lives: end of file means it is gone.
        readable, _, _ = select.select([parent.stdout], [], [], 60)
        assert readable and parent.stdout.read() == b""
    finally:
        parent.stdin.close()
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_synthetic_cleans_a_killed_runs_temporary_folder(tmp_path, monkeypatch, capsys):
    from ilov3splat_ns.synthetic import scene as scene_module

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".scene.tmp-{int(dead.stdout)}-abcd"
    (stale / "images").mkdir(parents=True)  # what kill -9 in the middle of a generation leaves
    (tmp_path / "mine.txt").write_text("keep me")
    before = tree_hashes(tmp_path / "mine.txt")
    flags = ["--output-dir", tmp_path / "scene", "--num-views", "2", "--width", "16", "--height", "12"]
    code, _, err = call(lambda: scene_module.entrypoint(None), flags, monkeypatch, capsys)
    assert code == 0 and "error" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt", "scene"]
    assert tree_hashes(tmp_path / "mine.txt") == before

    def terminated(config, folder):  # SIGTERM while the views are written
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(scene_module, "_write_scene", terminated)
    before = tree_hashes(tmp_path)
    code, _, err = call(lambda: scene_module.entrypoint(None), [*flags, "--overwrite"], monkeypatch, capsys)
    assert code == 143 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt", "scene"] and tree_hashes(tmp_path) == before


# --- cache and view shards ---


@pytest.fixture(scope="module")
def one_shard(base_scene, tmp_path_factory) -> Path:
    """The scene with only `--shard 0/2` of an ilov3splat-preprocess cache done (tiny random-weight models)."""
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess.cli import preprocess_scene

    scene = Path(shutil.copytree(base_scene, tmp_path_factory.mktemp("shard") / "scene"))
    shutil.rmtree(scene / "ilov3splat_cache")
    report = preprocess_scene(tiny_config(scene, shard="0/2", pyramid_num_scales=2, dino_pca_views=3))
    # Only this shard's views count: the other shard's are neither computed nor "kept".
    assert report.computed == {s: 6 for s in report.computed} and report.reused == {s: 0 for s in report.reused}
    return scene


@pytest.fixture
def shard_scene(one_shard, tmp_path) -> Path:
    return Path(shutil.copytree(one_shard, tmp_path / "scene"))


def test_shard_with_other_settings_keeps_the_other_shards_files(shard_scene, capsys):
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess import cli as preprocess_cli

    before = tree_hashes(shard_scene)
    config = tiny_config(shard_scene, shard="1/2", pyramid_num_scales=2, dino_pca_views=3, sam_points_per_side=5)
    code, err = call_guarded(lambda: preprocess_cli.preprocess_scene(config), capsys)
    line = assert_one_line_error(code, err, "--shard 1/2", "shard 0/2", "--sam-points-per-side 6 there, 5 here")
    assert "nothing was changed" in line
    assert tree_hashes(shard_scene) == before


def test_finalize_only_names_the_shards_of_other_settings(shard_scene, capsys):
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess import cli as preprocess_cli

    before = tree_hashes(shard_scene)
    config = tiny_config(shard_scene, finalize_only=True, pyramid_num_scales=3, dino_pca_views=3)
    code, err = call_guarded(lambda: preprocess_cli.preprocess_scene(config), capsys)
    assert_one_line_error(code, err, "--finalize-only", "shard 0/2", "--pyramid-num-scales 2 there, 3 here")
    assert tree_hashes(shard_scene) == before


@pytest.mark.parametrize(
    ("flag", "value", "valid"),
    [
        ("--sam-pred-iou-thresh", "1.5", "[0, 1]"),
        ("--sam-stability-score-thresh", "-0.1", "[0, 1]"),
        ("--mask-nms-score-thresh", "2", "below 1"),
    ],
)
def test_out_of_range_sam_thresholds_are_refused(scene, flag, value, valid, monkeypatch, capsys):
    from ilov3splat_ns.preprocess import cli as preprocess_cli

    before = tree_hashes(scene)
    code, _, err = call(preprocess_cli.entrypoint, ["--data", scene, flag, value], monkeypatch, capsys)
    assert_one_line_error(code, err, f"{flag} {float(value)!r}", valid)
    assert tree_hashes(scene) == before


@pytest.mark.parametrize(("error", "meaning"), [(errno.EROFS, "read-only"), (errno.ENOSPC, "disk is full")])
def test_cache_writer_os_errors_name_flags_the_command_has(scene, error, meaning, monkeypatch, capsys):
    failing_writes(monkeypatch, scene, error)
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--cache-dir-name", "new_cache")
    line = assert_one_line_error(code, err, str(scene), meaning, "--data")
    assert "--output-dir" not in line
    assert tree_hashes(scene) == before


def test_disk_full_in_the_middle_of_a_cache_names_the_file_and_data(scene, monkeypatch, capsys):
    failing_writes(monkeypatch, scene / "new_cache" / "clip", errno.ENOSPC)  # the up-front check passes
    before = tree_hashes(scene)
    code, _, err = oracle(scene, monkeypatch, capsys, "--cache-dir-name", "new_cache")
    line = assert_one_line_error(code, err, scene / "new_cache" / "clip", "disk is full", "--data")
    assert "--output-dir" not in line
    assert {path: digest for path, digest in tree_hashes(scene).items() if path in before} == before
    assert not (scene / "new_cache" / "manifest.json").exists()


def test_preprocess_read_only_scene_names_data(preprocessed, monkeypatch, capsys):
    from tiny_models import tiny_config

    from ilov3splat_ns.preprocess import cli as preprocess_cli

    failing_writes(monkeypatch, preprocessed, errno.EROFS)
    before = tree_hashes(preprocessed)
    config = tiny_config(preprocessed, cache_dir_name="other_cache")
    code, err = call_guarded(lambda: preprocess_cli.preprocess_scene(config), capsys)
    line = assert_one_line_error(code, err, str(preprocessed), "read-only", "--data")
    assert "--output-dir" not in line
    assert tree_hashes(preprocessed) == before
