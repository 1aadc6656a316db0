"""Semantic cache layout v2: writer/reader round trip, laziness, invalidation, bad caches, LangSplat reader,
oracle cache from ground truth, and per-pixel targets against hand-computed values."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from ilov3splat_ns.data.targets import pixel_centers_uv, sample_view_targets
from ilov3splat_ns.encoders.base import TextEncoder, TextEncoderSpec
from ilov3splat_ns.encoders.oracle import category_embedding
from ilov3splat_ns.encoders.registry import build_text_encoder
from ilov3splat_ns.formats.cache_layout import CacheError, CacheNotFoundError
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.formats.cache_writer import CacheWriter
from ilov3splat_ns.formats.langsplat import LangSplatCache
from ilov3splat_ns.preprocess.oracle import (
    OracleCacheConfig,
    build_oracle_cache,
    entrypoint,
    instance_feature,
    oracle_view_arrays,
)

H, W = 24, 32


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def random_view(rng, height=H, width=W, num_masks=3, clip_dim=8, dino_dim=4, scales=2, grid=(3, 4)):
    return {
        "masks": rng.integers(-1, num_masks, (height, width)),
        "clip": unit(rng.normal(size=(num_masks, clip_dim))),
        "pyramid": unit(rng.normal(size=(scales, *grid, clip_dim))),
        "dino": rng.normal(size=(6, 8, dino_dim)),
    }


STAGE_CONFIGS = {
    "masks": {"model": "sam-test"},
    "clip": {"model": "clip-test"},
    "pyramid": {"scales": [0.1, 0.3]},
    "dino": {"model": "dino-test"},
}


def write_cache(scene: Path, views: dict, stage_configs=STAGE_CONFIGS, producer="preprocess") -> SemanticCache:
    writer = CacheWriter(
        scene,
        producer,
        stage_configs,
        TextEncoderSpec.make("clip", 8, "test", pretrained="", random_weights_seed=None),
        dino_dim=4,
    )
    for stem, arrays in views.items():
        for stage in stage_configs:
            writer.write_view(stage, stem, arrays[stage])
    return writer.finalize(expected_stems=list(views))


@pytest.fixture()
def cache_scene(tmp_path):
    rng = np.random.default_rng(0)
    views = {f"frame_{i:05d}": random_view(rng) for i in range(3)}
    write_cache(tmp_path, views)
    return tmp_path, views


# ---------------------------------------------------------------------------------------------------------------
# Layout, round trip, laziness


def test_round_trip_and_manifest(cache_scene):
    scene, views = cache_scene
    cache = SemanticCache.open(scene)
    manifest = json.loads((scene / "ilov3splat_cache" / "manifest.json").read_text())
    assert manifest["format"] == "ilov3splat-cache" and manifest["version"] == 2
    assert manifest["text_encoder"] == {
        "kind": "clip",
        "dim": 8,
        "model": "test",
        "pretrained": "",
        "random_weights_seed": None,
    }
    assert manifest["producer"] == "preprocess" and manifest["synthetic"] is False
    assert (manifest["clip_dim"], manifest["dino_dim"]) == (8, 4)
    assert manifest["stages"]["pyramid"]["scales"] == [0.1, 0.3]
    assert set(manifest["stages"]) == {"masks", "clip", "pyramid", "dino"}
    assert manifest["views"]["frame_00001"] == {"height": H, "width": W, "num_masks": 3}
    assert cache.stems == sorted(views)
    for stem, arrays in views.items():
        view = cache.view(stem)
        assert view.masks.dtype == np.int16 and view.clip.dtype == np.float16
        np.testing.assert_array_equal(view.masks, arrays["masks"])
        np.testing.assert_array_equal(view.clip, arrays["clip"].astype(np.float16))
        np.testing.assert_array_equal(view.pyramid, arrays["pyramid"].astype(np.float16))
        np.testing.assert_array_equal(view.dino, arrays["dino"].astype(np.float16))
        assert view.pyramid_scales == (0.1, 0.3) and view.num_masks == 3 and view.dino_dim == 4


def test_arrays_are_memory_mapped_and_files_plain_npy(cache_scene):
    scene, _ = cache_scene
    view = SemanticCache.open(scene).view("frame_00000")
    for array in (view.masks, view.clip, view.pyramid, view.dino):
        assert isinstance(array, np.memmap) and not array.flags.writeable
    # Plain uncompressed .npy without pickles: numpy itself maps it.
    mapped = np.load(scene / "ilov3splat_cache" / "pyramid" / "frame_00000.npy", mmap_mode="r", allow_pickle=False)
    assert isinstance(mapped, np.memmap) and mapped.shape == (2, 3, 4, 8)


def test_optional_stages_and_large_mask_ids(tmp_path):
    rng = np.random.default_rng(1)
    view = random_view(rng, num_masks=3)
    view["masks"] = np.full((H, W), -1)
    view["masks"][0, 0] = 40000  # does not fit int16
    view["clip"] = unit(rng.normal(size=(40001, 8)))
    cache = write_cache(tmp_path, {"a": view}, {"masks": {}, "clip": {}})
    loaded = cache.view("a")
    assert loaded.pyramid is None and loaded.dino is None and cache.dino_dim is None
    assert loaded.masks.dtype == np.int32 and int(loaded.masks[0, 0]) == 40000


def test_resume_keeps_finished_views_and_invalidates_changed_stages(cache_scene):
    scene, views = cache_scene
    root = scene / "ilov3splat_cache"
    writer = CacheWriter(
        scene,
        "preprocess",
        STAGE_CONFIGS,
        TextEncoderSpec.make("clip", 8, "test", pretrained="", random_weights_seed=None),
        dino_dim=4,
    )
    # The old manifest is gone while a build runs: readers never see half old, half new files.
    with pytest.raises(CacheNotFoundError, match="unfinished build"):
        SemanticCache.open(scene)
    assert all(writer.has_view(s, "frame_00002") for s in STAGE_CONFIGS)
    assert writer.reused == {"masks": 3, "clip": 3, "pyramid": 3, "dino": 3}
    writer.finalize()
    # Changing the masks config makes masks and clip (indexed by mask id) stale; pyramid and dino stay.
    changed = dict(STAGE_CONFIGS, masks={"model": "sam-other"})
    # A finished cache is never discarded by accident: other settings need overwrite (--overwrite).
    with pytest.raises(CacheError, match="other settings .*discard its masks, clip files"):
        CacheWriter(
            scene,
            "preprocess",
            changed,
            TextEncoderSpec.make("clip", 8, "test", pretrained="", random_weights_seed=None),
            dino_dim=4,
        )
    writer = CacheWriter(
        scene,
        "preprocess",
        changed,
        TextEncoderSpec.make("clip", 8, "test", pretrained="", random_weights_seed=None),
        dino_dim=4,
        overwrite=True,
    )
    assert not writer.has_view("masks", "frame_00000") and not writer.has_view("clip", "frame_00000")
    assert writer.has_view("pyramid", "frame_00000") and writer.has_view("dino", "frame_00000")
    assert not list((root / "clip").glob("*.npy"))
    with pytest.raises(CacheError, match="has pyramid but no masks"):
        writer.finalize()


def test_writer_rejects_bad_arrays(tmp_path):
    writer = CacheWriter(
        tmp_path,
        "preprocess",
        STAGE_CONFIGS,
        TextEncoderSpec.make("clip", 8, "test", pretrained="", random_weights_seed=None),
        dino_dim=4,
    )
    rng = np.random.default_rng(2)
    with pytest.raises(CacheError, match="unit-normalised"):
        writer.write_view("clip", "a", rng.normal(size=(3, 8)) * 3)
    with pytest.raises(CacheError, match="last dim 8"):
        writer.write_view("clip", "a", unit(rng.normal(size=(3, 7))))
    with pytest.raises(CacheError, match=">= -1"):
        writer.write_view("masks", "a", np.full((4, 4), -2))
    with pytest.raises(CacheError, match="3 scales, the pyramid config has 2"):
        writer.write_view("pyramid", "a", unit(rng.normal(size=(3, 2, 2, 8))))
    with pytest.raises(CacheError, match="invalid view name"):
        writer.write_view("masks", "../a", np.zeros((4, 4), int))
    writer.write_view("masks", "a", np.full((4, 4), 5))
    writer.write_view("clip", "a", unit(rng.normal(size=(3, 8))))
    writer.write_view("pyramid", "a", unit(rng.normal(size=(2, 2, 2, 8))))
    writer.write_view("dino", "a", rng.normal(size=(2, 2, 4)))
    with pytest.raises(CacheError, match="mask id 5 but clip/a.npy has only 3 rows"):
        writer.finalize()


# ---------------------------------------------------------------------------------------------------------------
# Bad caches: one line naming the file/view and the command


def _rebuild_hint(scene: Path) -> str:
    return f"ilov3splat-preprocess --data {scene}"


def test_missing_cache_and_missing_view(cache_scene, tmp_path_factory):
    scene, _ = cache_scene
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(CacheNotFoundError) as err:
        SemanticCache.open(empty)
    assert "manifest.json" in str(err.value) and _rebuild_hint(empty) in str(err.value)
    cache = SemanticCache.open(scene)
    with pytest.raises(CacheNotFoundError) as err:
        cache.view("frame_00099")
    assert "'frame_00099'" in str(err.value) and _rebuild_hint(scene) in str(err.value)
    (scene / "ilov3splat_cache" / "dino" / "frame_00001.npy").unlink()
    with pytest.raises(CacheNotFoundError) as err:
        cache.view("frame_00001")
    message = str(err.value)
    assert "dino/frame_00001.npy" in message and "missing dino file" in message and _rebuild_hint(scene) in message
    assert "\n" not in message


@pytest.mark.parametrize(
    "damage, expected",
    [
        ("dtype", "clip of view 'frame_00001' has dtype float32, expected float16"),
        ("shape", "clip of view 'frame_00001' has shape [2, 8], expected [3, 8]"),
        ("truncated", "corrupt .npy file (truncated"),
        ("garbage", "corrupt .npy file"),
        ("pickle", "holds Python objects"),
    ],
)
def test_bad_view_files_rejected(cache_scene, damage, expected):
    scene, views = cache_scene
    path = scene / "ilov3splat_cache" / "clip" / "frame_00001.npy"
    clip = views["frame_00001"]["clip"]
    if damage == "dtype":
        np.save(path, clip.astype(np.float32))
    elif damage == "shape":
        np.save(path, clip[:2].astype(np.float16))
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:-10])
    elif damage == "garbage":
        path.write_bytes(b"not an npy file at all")
    elif damage == "pickle":
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cache = SemanticCache.open(scene)
    with pytest.raises(CacheError) as err:
        cache.view("frame_00001")
    message = str(err.value)
    assert expected in message and "clip/frame_00001.npy" in message and _rebuild_hint(scene) in message
    assert "\n" not in message
    cache.view("frame_00000")  # other views unaffected


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda m: m.update(version=1), "cache version 1, this code reads version 2"),
        (lambda m: m.update(format="other"), "not an ilov3splat-cache manifest"),
        (lambda m: m["stages"].pop("clip"), "required stage 'clip' is missing"),
        (lambda m: m["views"]["frame_00000"].pop("num_masks"), "view 'frame_00000' needs integer"),
        (lambda m: m["stages"]["dino"].update(config_hash="0" * 16), "stage 'dino' was changed after the manifest"),
    ],
)
def test_bad_manifest_rejected(cache_scene, edit, expected):
    scene, _ = cache_scene
    path = scene / "ilov3splat_cache" / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    with pytest.raises(CacheError) as err:
        SemanticCache.open(scene)
    assert expected in str(err.value) and _rebuild_hint(scene) in str(err.value)


def test_corrupt_manifest_rejected(cache_scene):
    scene, _ = cache_scene
    (scene / "ilov3splat_cache" / "manifest.json").write_text('{"format": ')
    with pytest.raises(CacheError, match="corrupt manifest"):
        SemanticCache.open(scene)


# ---------------------------------------------------------------------------------------------------------------
# LangSplat reader


def write_langsplat_view(folder: Path, image_name: str, level_masks: list, embed_dim: int, rng) -> np.ndarray:
    """Write one view exactly as LangSplat's preprocess.py does: per level j, a map with local ids (painted in
    order, later masks over earlier ones), ids of levels j >= 1 offset by the cumulative counts of the levels
    before, stacked [4, H, W] float32; features of all levels concatenated, float32 [sum K, D]."""
    lengths = [len(masks) for masks in level_masks]
    cumsum = np.cumsum(lengths)
    seg_maps = []
    for j, masks in enumerate(level_masks):
        seg = -np.ones((H, W), dtype=np.int32)
        for i, mask in enumerate(masks):
            seg[mask] = i
        if j > 0:
            assert seg.max() == lengths[j] - 1
            seg[seg != -1] += cumsum[j - 1]
        seg_maps.append(seg)
    seg_maps = np.stack(seg_maps).astype(np.float32)  # torch.zeros((N, 4, H, W)) in LangSplat: float32
    features = unit(rng.normal(size=(sum(lengths), embed_dim))).astype(np.float32)
    stem = image_name.split(".")[0]
    np.save(folder / f"{stem}_s.npy", seg_maps)
    np.save(folder / f"{stem}_f.npy", features)
    return features


def test_langsplat_reader_exposes_whole_level(tmp_path):
    rng = np.random.default_rng(3)
    folder = tmp_path / "language_features"
    folder.mkdir()
    rows, cols = np.mgrid[:H, :W]

    def box(y0, y1, x0, x1):
        return (rows >= y0) & (rows < y1) & (cols >= x0) & (cols < x1)

    levels = [
        [box(0, 5, 0, 5), box(2, 8, 2, 8)],  # default: 2 masks
        [box(0, 3, 0, 3)],  # s: 1
        [box(10, 20, 10, 20), box(0, 4, 20, 30), box(12, 14, 12, 14)],  # m: 3
        [box(0, 12, 0, 16), box(12, 24, 16, 32), box(0, 24, 28, 32)],  # l: 3 (the third overlaps the second)
    ]
    features = write_langsplat_view(folder, "frame_00007.jpg", levels, 16, rng)
    cache = LangSplatCache.open(tmp_path)
    assert cache.key_for_image("images/frame_00007.jpg") == "frame_00007" and cache.has_view("frame_00007")
    assert cache.view_size("frame_00007") == (H, W) and cache.clip_dim == 16
    view = cache.view("frame_00007")
    expected = -np.ones((H, W), dtype=np.int32)
    expected[box(0, 12, 0, 16)] = 0
    expected[box(12, 24, 16, 32)] = 1
    expected[box(0, 24, 28, 32)] = 2
    np.testing.assert_array_equal(view.masks, expected)
    assert view.num_masks == 3 and view.metadata["langsplat_row_offset"] == 6
    np.testing.assert_array_equal(view.clip, features[6:9])
    assert isinstance(view.clip, np.memmap)
    # The m level through the same interface.
    m_view = LangSplatCache.open(tmp_path, level="m").view("frame_00007")
    np.testing.assert_array_equal(m_view.clip, features[3:6])
    assert m_view.masks[15, 15] == 0 and m_view.masks[13, 13] == 2 and m_view.masks[2, 25] == 1
    # Targets work on it: no pyramid, so the target is the mask embedding, invalid off masks.
    uv = pixel_centers_uv(torch.tensor([0, 20, 5]), torch.tensor([0, 20, 20]), H, W)
    clip_target, valid, mask_ids, dino = sample_view_targets(view, uv)
    assert mask_ids.tolist() == [0, 1, -1] and valid.tolist() == [True, True, False] and dino is None
    torch.testing.assert_close(clip_target[:2], torch.from_numpy(features[6:8]))


def test_langsplat_bad_files(tmp_path):
    folder = tmp_path / "language_features"
    folder.mkdir()
    with pytest.raises(CacheNotFoundError, match="preprocess.py --dataset_path"):
        LangSplatCache.open(tmp_path)
    np.save(folder / "a_s.npy", np.zeros((3, H, W), np.float32))
    np.save(folder / "a_f.npy", np.zeros((2, 8), np.float32))
    with pytest.raises(CacheError, match=r"a_s.npy: LangSplat seg maps must be numeric \[4, H, W\]"):
        LangSplatCache.open(tmp_path).view("a")
    np.save(folder / "a_s.npy", np.full((4, H, W), 5, np.float32))
    with pytest.raises(CacheError, match="spans rows"):
        LangSplatCache.open(tmp_path).view("a")


# ---------------------------------------------------------------------------------------------------------------
# Oracle cache from ground truth


def write_ground_truth_scene(scene: Path, num_views: int = 3) -> dict:
    """instances.json + instances/<stem>.png (uint16) + a transforms.json listing the frames.

    Instances: 1, 2 = mug (two instances of one category), 3 = book, 300 = lamp (id > 255, only in view 0)."""
    (scene / "instances").mkdir(parents=True)
    categories = {1: "mug", 2: "mug", 3: "book", 300: "lamp"}
    (scene / "instances.json").write_text(
        json.dumps(
            {
                "version": 1,
                "categories": ["mug", "book", "lamp"],
                "instances": {str(k): {"category": v} for k, v in categories.items()},
            }
        )
    )
    maps = {}
    for i in range(num_views):
        instance_map = np.zeros((H, W), dtype=np.uint16)
        instance_map[2:10, 2 + i : 12 + i] = 1
        instance_map[12:22, 4:12] = 2
        instance_map[4:18, 18:26] = 3
        if i == 0:
            instance_map[0:4, 28:32] = 300
        stem = f"frame_{i:05d}"
        Image.fromarray(instance_map).save(scene / "instances" / f"{stem}.png")
        maps[stem] = instance_map
    frames = [{"file_path": f"images/{stem}.png", "transform_matrix": np.eye(4).tolist()} for stem in maps]
    (scene / "transforms.json").write_text(
        json.dumps({"w": W, "h": H, "fl_x": 30, "fl_y": 30, "cx": W / 2, "cy": H / 2, "frames": frames})
    )
    return {"categories": categories, "maps": maps}


@pytest.fixture()
def oracle_scene(tmp_path):
    gt = write_ground_truth_scene(tmp_path)
    config = OracleCacheConfig(
        data=tmp_path,
        clip_dim=32,
        dino_dim=6,
        pyramid_scales=(0.25, 0.5),
        pyramid_grid_long_side=8,
        dino_long_side=8,
        seed=5,
        background_mask=False,
    )
    return tmp_path, gt, config, build_oracle_cache(config)


def test_oracle_background_mask(tmp_path):
    gt = write_ground_truth_scene(tmp_path)
    cache = build_oracle_cache(OracleCacheConfig(data=tmp_path, clip_dim=32, pyramid=False, dino=False))
    encoder = build_text_encoder(SemanticCache.open(tmp_path).text_encoder)
    background = encoder.encode_text(["background"])[0].numpy()
    for stem, instance_map in gt["maps"].items():
        view = cache.view(stem)
        masks = np.asarray(view.masks)
        # No depth maps in this scene: every background pixel belongs to the background mask, the last one.
        assert (masks >= 0).all()
        k = view.num_masks - 1
        np.testing.assert_array_equal(masks == k, instance_map == 0)
        np.testing.assert_allclose(view.clip[k].astype(np.float32), background, atol=1e-3)
        assert float(np.abs(view.clip[:k].astype(np.float32) @ background).max()) < 0.5


def test_oracle_view_without_instances_has_no_targets(tmp_path):
    # A view that sees only background: no masks, and no tile embedding anywhere in the pyramid.
    config = OracleCacheConfig(data=tmp_path, clip_dim=32, dino_dim=8)
    out = oracle_view_arrays(np.zeros((24, 32), np.int64), {}, config)
    assert (out["masks"] == -1).all() and out["clip"].shape == (0, 32) and out["instance_ids"] == []
    assert out["pyramid"].shape[0] == len(config.pyramid_scales) and not out["pyramid"].any()
    assert out["dino"].shape[-1] == 8 and np.isfinite(out["dino"]).all()


def test_oracle_masks_and_embeddings(oracle_scene):
    scene, gt, config, cache = oracle_scene
    assert cache.producer == "oracle" and cache.synthetic is True
    assert "SYNTHETIC" in cache.manifest["producer_info"]["note"]
    encoder = build_text_encoder(SemanticCache.open(scene).text_encoder)
    assert isinstance(encoder, TextEncoder) and encoder.embedding_dim == 32
    for stem, instance_map in gt["maps"].items():
        view = cache.view(stem)
        instance_ids = np.asarray(view.metadata["instance_ids"])
        masks = np.asarray(view.masks)
        assert (masks == -1).sum() == (instance_map == 0).sum()
        np.testing.assert_array_equal(instance_ids[masks[masks >= 0]], instance_map[instance_map > 0])
        for k, instance_id in enumerate(instance_ids):
            text = encoder.encode_text([gt["categories"][int(instance_id)]])[0]
            np.testing.assert_allclose(view.clip[k].astype(np.float32), text.numpy(), atol=1e-3)
        mugs = [k for k, i in enumerate(instance_ids) if gt["categories"][int(i)] == "mug"]
        assert len(mugs) == 2
        np.testing.assert_array_equal(view.clip[mugs[0]], view.clip[mugs[1]])
    assert cache.view("frame_00000").num_masks == 4 and cache.view("frame_00001").num_masks == 3
    # Deterministic, independent of the scene: same name + seed -> same vector; case and spacing ignored.
    np.testing.assert_array_equal(category_embedding("Mug ", 32, 5), encoder.encode_text(["mug"])[0].numpy())
    # Unknown strings are orthogonal to every category, deterministic, and distinct from each other.
    known = encoder.encode_text(["mug", "book", "lamp"])
    unknown = encoder.encode_text(["zebra", "banana", "zebra"])
    assert float((unknown @ known.T).abs().max()) < 1e-5
    torch.testing.assert_close(unknown.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(unknown[0], unknown[2])
    assert float(unknown[0] @ unknown[1]) < 0.9


def test_oracle_pyramid_and_dino_values(oracle_scene):
    scene, gt, config, cache = oracle_scene
    view = cache.view("frame_00001")
    instance_map = gt["maps"]["frame_00001"]
    mug, book = category_embedding("mug", 32, 5), category_embedding("book", 32, 5)
    assert view.pyramid.shape == (2, 6, 8, 32)  # grid: 8 along the width, 6 = 8·24/32 along the height
    # Tile centres: ((j + .5)·4, (i + .5)·4) px. Scale 0.25: tile side 6 px. Tile (row 2, col 2) is centred at
    # pixel (10, 10): rows 7..12, cols 7..12 hold mug (rows 7-9 instance 1, row 12 instance 2) and background:
    # normalised mean = the mug vector.
    np.testing.assert_allclose(view.pyramid[0, 2, 2].astype(np.float32), mug, atol=2e-3)
    # Tile (row 2, col 5) centred at (10, 22): rows 7..12, cols 19..24 = book only.
    np.testing.assert_allclose(view.pyramid[0, 2, 5].astype(np.float32), book, atol=2e-3)
    # Scale 0.5: side 12 px. Tile (row 3, col 4) centred at (14, 18): rows 8..19, cols 12..23; hand count of each
    # category's pixels: mug (instance 2, cols 4..11 -> none; instance 1, rows 2..9 cols 3..12 -> rows 8-9 × col
    # 12 = 2 px) and book (rows 8..17 × cols 18..23 = 60 px).
    rows, cols = slice(8, 20), slice(12, 24)
    tile = instance_map[rows, cols]
    counts = {name: int(np.isin(tile, ids).sum()) for name, ids in (("mug", [1, 2]), ("book", [3]))}
    assert counts == {"mug": 2, "book": 60}
    expected = unit(2 * mug + 60 * book)
    np.testing.assert_allclose(view.pyramid[1, 3, 4].astype(np.float32), expected, atol=2e-3)
    # Background-only tiles carry no embedding.
    assert np.abs(view.pyramid[0, 0, 7].astype(np.float32)).max() == 0  # rows 0..3, cols 27..32: background
    # DINO: 8×6 cells of 4×4 px; cell (1, 5) = rows 4..7, cols 20..23 is inside the book.
    assert view.dino.shape == (6, 8, 6)
    projection_free = instance_feature(3, 6, 5)
    position = view.dino[1, 5].astype(np.float32) - projection_free
    assert 0 < np.linalg.norm(position) < 0.1 * np.sqrt(6)  # a little position code, no more
    # A cell straddling two instances is the area-weighted mean of their vectors (plus the same position code).
    other = build_oracle_cache(
        OracleCacheConfig(
            data=scene,
            clip_dim=32,
            dino_dim=6,
            pyramid=False,
            dino_long_side=8,
            seed=5,
            dino_position_weight=0.0,
            cache_dir_name="no_position",
            background_mask=False,
        )
    )
    cell = other.view("frame_00001").dino[2, 0].astype(np.float32)  # rows 8..11, cols 0..3: cols 3 rows 8-9 mug
    fraction_mug = 2 / 16
    expected_cell = fraction_mug * instance_feature(1, 6, 5) + (1 - fraction_mug) * instance_feature(0, 6, 5)
    np.testing.assert_allclose(cell, expected_cell, atol=2e-3)
    assert other.pyramid_scales is None and "pyramid" not in other.stages


def test_oracle_cli(oracle_scene, tmp_path_factory, monkeypatch, capsys):
    scene, _, _, _ = oracle_scene
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "ilov3splat-oracle-cache",
            "--data",
            str(scene),
            "--clip-dim",
            "16",
            "--dino-dim",
            "3",
            "--no-pyramid",
            "--cache-dir-name",
            "cli_cache",
        ],
    )
    entrypoint()
    assert "SYNTHETIC" in capsys.readouterr().out
    cache = SemanticCache.open(scene, "cli_cache")
    assert cache.clip_dim == 16 and cache.dino_dim == 3 and set(cache.stages) == {"masks", "clip", "dino"}
    empty = tmp_path_factory.mktemp("no_gt")
    monkeypatch.setattr(sys, "argv", ["ilov3splat-oracle-cache", "--data", str(empty)])
    with pytest.raises(SystemExit) as exit_info:
        entrypoint()
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and "instances.json" in error and "\n" not in error


def test_oracle_requires_ground_truth_for_every_frame(tmp_path):
    write_ground_truth_scene(tmp_path)
    (tmp_path / "instances" / "frame_00002.png").unlink()
    with pytest.raises(CacheError, match="no instance map for view 'frame_00002'"):
        build_oracle_cache(OracleCacheConfig(data=tmp_path, clip_dim=8))


def test_oracle_rejects_frames_with_the_same_stem(tmp_path):
    write_ground_truth_scene(tmp_path)
    transforms = json.loads((tmp_path / "transforms.json").read_text())
    first = transforms["frames"][0]["file_path"]
    transforms["frames"][1]["file_path"] = str(Path(first).with_suffix(".jpg"))
    (tmp_path / "transforms.json").write_text(json.dumps(transforms))
    stem = Path(first).stem
    with pytest.raises(CacheError, match=f"transforms.json: frames share the file name \\(stem '{stem}'\\)"):
        build_oracle_cache(OracleCacheConfig(data=tmp_path, clip_dim=8))
    assert not (tmp_path / "ilov3splat_cache" / "manifest.json").exists()


# ---------------------------------------------------------------------------------------------------------------
# Targets at pixels


def _toy_view(pyramid: np.ndarray, scales=(0.1, 0.3)) -> ViewCache:
    masks = np.full((4, 4), -1, dtype=np.int16)
    masks[:2, :2] = 0
    masks[2:, 2:] = 1
    clip = unit(np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])).astype(np.float16)
    dino = np.arange(2 * 2 * 3, dtype=np.float16).reshape(2, 2, 3)
    return ViewCache("toy", 4, 4, masks, clip, pyramid.astype(np.float16), tuple(scales), dino)


def test_targets_hand_computed():
    rng = np.random.default_rng(4)
    pyramid = unit(rng.normal(size=(2, 2, 2, 4))).astype(np.float16).astype(np.float32)
    pyramid[:, 1, 1] = 0  # a tile without embedding
    view = _toy_view(pyramid)
    uv = torch.tensor([[0.5, 0.5], [0.1, 0.1], [0.375, 0.125], [0.9, 0.1], [0.9, 0.9]])
    scale = torch.tensor([0.15, 0.3, 0.2, 0.05, 0.5])
    clip_target, valid, mask_ids, dino = sample_view_targets(view, uv, scale, mask_weight=0.25)
    m0, m1 = np.eye(4)[0], np.eye(4)[1]
    # Pixel 0: uv (.5, .5) lies at the centre of the 2×2 grid (equal corner weights); nearest mask cell (2, 2) = 1;
    # scale .15 is 1/4 of the way from .1 to .3.
    tile0 = unit(0.75 * pyramid[0].reshape(4, 4).mean(0) + 0.25 * pyramid[1].reshape(4, 4).mean(0))
    expected0 = unit(0.25 * m1 + 0.75 * tile0)
    # Pixel 1: uv (.1, .1) is left/above the first tile centre (.25): clamped to tile (0, 0); scale .3 = last.
    expected1 = unit(0.25 * m0 + 0.75 * unit(pyramid[1, 0, 0]))

    # Pixel 2: u = .375 -> grid x = .375·2 − .5 = .25, v = .125 -> clamped 0; scale .2 halfway; mask cell (0, 1) = 0.
    def spatial(s):
        return 0.75 * pyramid[s, 0, 0] + 0.25 * pyramid[s, 0, 1]

    expected2 = unit(0.25 * m0 + 0.75 * unit(0.5 * spatial(0) + 0.5 * spatial(1)))
    # Pixel 3: no mask at cell (0, 3): the tile alone (scale clamped to .1), tile (0, 1).
    expected3 = unit(pyramid[0, 0, 1])
    np.testing.assert_allclose(
        clip_target[:4].numpy(), np.stack([expected0, expected1, expected2, expected3]), atol=1e-5
    )
    # Pixel 4: mask 1 and the empty tile (1, 1): the mask alone.
    np.testing.assert_allclose(clip_target[4].numpy(), m1, atol=1e-6)
    assert mask_ids.tolist() == [1, 0, 0, -1, 1] and valid.all()
    # DINO bilinear: uv (.5, .5) averages the four cells; uv (.1, .1) clamps to cell (0, 0).
    dino_map = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    np.testing.assert_allclose(dino[0].numpy(), dino_map.reshape(4, 3).mean(0))
    np.testing.assert_allclose(dino[1].numpy(), dino_map[0, 0])


def test_targets_invalid_without_mask_or_tile_and_scale_none():
    rng = np.random.default_rng(5)
    pyramid = unit(rng.normal(size=(2, 2, 2, 4))).astype(np.float16).astype(np.float32)
    pyramid[:, 0, 1] = 0
    view = _toy_view(pyramid)
    # uv (.9, .1): no mask, and the only tile (0, 1) near it is empty -> invalid.
    clip_target, valid, mask_ids, _ = sample_view_targets(view, torch.tensor([[0.9, 0.1]]), torch.tensor([0.2]))
    assert valid.tolist() == [False] and mask_ids.tolist() == [-1] and float(clip_target.abs().max()) == 0
    # Without a scale the tile is the normalised mean of each scale's unit tile (FMGS-style average).
    uv = torch.tensor([[0.1, 0.9]])
    target, valid, _, _ = sample_view_targets(view, uv, None, mask_weight=0.0)
    np.testing.assert_allclose(target[0].numpy(), unit(unit(pyramid[0, 1, 0]) + unit(pyramid[1, 1, 0])), atol=1e-5)
    # mask_weight = 1: pure mask target.
    target, _, _, _ = sample_view_targets(view, torch.tensor([[0.1, 0.1]]), torch.tensor([0.2]), mask_weight=1.0)
    np.testing.assert_allclose(target[0].numpy(), np.eye(4)[0], atol=1e-6)


def test_targets_bilinear_matches_grid_sample():
    """Spatial interpolation = torch grid_sample (align_corners=False, border padding) at one cached scale."""
    rng = np.random.default_rng(6)
    pyramid = unit(rng.normal(size=(1, 5, 7, 8))).astype(np.float16)
    dino = rng.normal(size=(3, 4, 5)).astype(np.float16)
    view = ViewCache("v", 10, 14, np.full((10, 14), -1, np.int16), np.zeros((0, 8), np.float16), pyramid, (0.2,), dino)
    uv = torch.rand(200, 2, generator=torch.Generator().manual_seed(0)) * 1.2 - 0.1
    target, valid, _, dino_target = sample_view_targets(view, uv, torch.full((200,), 0.2))
    grid = (uv * 2 - 1)[None, None]  # [1, 1, P, 2] in (x, y)

    def reference(fmap):
        return F.grid_sample(
            torch.from_numpy(fmap.astype(np.float32)).permute(2, 0, 1)[None],
            grid,
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
        )[0, :, 0].T

    torch.testing.assert_close(target, F.normalize(reference(pyramid[0]), dim=-1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dino_target, reference(dino), atol=1e-5, rtol=1e-5)
    assert valid.all()


def test_targets_on_memmapped_cache_match_in_memory(cache_scene):
    scene, views = cache_scene
    view = SemanticCache.open(scene).view("frame_00002")
    arrays = views["frame_00002"]
    in_memory = ViewCache(
        "m",
        H,
        W,
        arrays["masks"].astype(np.int16),
        arrays["clip"].astype(np.float16),
        arrays["pyramid"].astype(np.float16),
        (0.1, 0.3),
        arrays["dino"].astype(np.float16),
    )
    generator = torch.Generator().manual_seed(1)
    rows, cols = torch.randint(0, H, (300,), generator=generator), torch.randint(0, W, (300,), generator=generator)
    uv = pixel_centers_uv(rows, cols, H, W)
    scale = torch.rand(300, generator=generator) * 0.4
    got, expected = sample_view_targets(view, uv, scale), sample_view_targets(in_memory, uv, scale)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b)
    # Mask ids at pixel centres are the map's values at those pixels.
    assert got.mask_ids.tolist() == arrays["masks"][rows.numpy(), cols.numpy()].tolist()
