"""Ilov3SplatDataManager on a 12-view 32×24 fixture scene read by nerfstudio's nerfstudio-data dataparser: each
batch carries the semantics of its own image (checked through an image whose red channel encodes the instance id),
at any downscale, and missing / mismatched caches fail with one line naming the view and the command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from PIL import Image

from ilov3splat_ns.data.datamanager import Ilov3SplatDataManager, Ilov3SplatDataManagerConfig, sizes_compatible
from ilov3splat_ns.encoders.base import TextEncoderSpec
from ilov3splat_ns.encoders.registry import build_text_encoder
from ilov3splat_ns.formats.cache_layout import CacheError, CacheNotFoundError
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.formats.cache_writer import CacheWriter
from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache

H, W, NUM_VIEWS = 24, 32, 12
RED_PER_INSTANCE = 40
CATEGORIES = {1: "mug", 2: "mug", 3: "book", 4: "lamp"}


def look_at_origin(position: np.ndarray) -> np.ndarray:
    """camera-to-world (OpenGL: the camera looks along -z, y up) at `position` looking at the origin."""
    forward = -position / np.linalg.norm(position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, up, -forward], axis=1)
    pose[:3, 3] = position
    return pose


def make_scene(scene: Path) -> dict:
    """transforms.json, images/frame_XXXXX.png (red = 40·instance id, green = 10·view), instances/*.png, .json."""
    (scene / "images").mkdir(parents=True)
    (scene / "instances").mkdir()
    maps, frames = {}, []
    for i in range(NUM_VIEWS):
        instance_map = np.zeros((H, W), dtype=np.uint16)
        instance_map[2:10, (i % 6) : (i % 6) + 10] = 1
        instance_map[13:22, 5:12] = 2  # odd edges: nearest resizing must pick cell 2i+1, not 2i
        instance_map[4:18, 18:26] = 3
        if i % 3 == 0:
            instance_map[18:24, 26:32] = 4
        stem = f"frame_{i:05d}"
        image = np.zeros((H, W, 3), dtype=np.uint8)
        image[..., 0] = instance_map * RED_PER_INSTANCE
        image[..., 1] = 10 * i
        Image.fromarray(image).save(scene / "images" / f"{stem}.png")
        Image.fromarray(instance_map).save(scene / "instances" / f"{stem}.png")
        maps[stem] = instance_map
        angle = 2 * np.pi * i / NUM_VIEWS
        position = np.array([3 * np.cos(angle), 3 * np.sin(angle), 1.0])
        frames.append({"file_path": f"images/{stem}.png", "transform_matrix": look_at_origin(position).tolist()})
    (scene / "transforms.json").write_text(
        json.dumps(
            {
                "camera_model": "OPENCV",
                "w": W,
                "h": H,
                "fl_x": 30.0,
                "fl_y": 30.0,
                "cx": W / 2,
                "cy": H / 2,
                "frames": frames,
            }
        )
    )
    (scene / "instances.json").write_text(
        json.dumps(
            {
                "version": 1,
                "categories": ["mug", "book", "lamp"],
                "instances": {str(k): {"category": v} for k, v in CATEGORIES.items()},
            }
        )
    )
    return maps


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("dm_scene")
    maps = make_scene(root)
    build_oracle_cache(
        OracleCacheConfig(
            data=root,
            clip_dim=16,
            dino_dim=4,
            pyramid_scales=(0.1, 0.3),
            pyramid_grid_long_side=8,
            dino_long_side=8,
            background_mask=False,
        )
    )
    return root, maps


def make_datamanager(data: Path, **overrides) -> Ilov3SplatDataManager:
    config = Ilov3SplatDataManagerConfig(
        dataparser=NerfstudioDataParserConfig(data=data, downscale_factor=1),
        cache_images="gpu",  # "gpu" caching just moves images to `device`, here the CPU (no pinned memory needed)
        **overrides,
    )
    return config.setup(device="cpu", test_mode="val")


def instance_ids_of(semantics) -> np.ndarray:
    """Global instance id per pixel from the batch's local mask ids (0 where no mask)."""
    lookup = np.asarray([0] + list(semantics.view.metadata["instance_ids"]))
    return lookup[semantics.mask_ids.numpy() + 1]


def test_every_batch_carries_its_own_views_semantics(scene):
    root, maps = scene
    datamanager = make_datamanager(root)
    num_train = len(datamanager.train_dataset)
    assert num_train == 11 and len(datamanager.eval_dataset) == 1
    seen = set()
    for step in range(num_train):
        camera, batch = datamanager.next_train(step)
        semantics = batch["semantics"]
        image = batch["image"]
        assert semantics.mask_ids.shape == image.shape[:2] and semantics.mask_ids.dtype == torch.int64
        # Alignment: the instance encoded in the image's red channel equals the cached mask's instance.
        red_instance = image[..., 0].float() * (255 if image.dtype == torch.float32 else 1) / RED_PER_INSTANCE
        np.testing.assert_array_equal(instance_ids_of(semantics), red_instance.round().numpy().astype(np.int64))
        view_index = int(round(float(image[0, 0, 1]) * (255 if image.dtype == torch.float32 else 1) / 10))
        assert semantics.stem == f"frame_{view_index:05d}"
        seen.add(semantics.stem)
        # Mask embeddings are the category embeddings.
        encoder = build_text_encoder(SemanticCache.open(root).text_encoder)
        categories = [CATEGORIES[i] for i in semantics.view.metadata["instance_ids"]]
        torch.testing.assert_close(semantics.mask_embeddings, encoder.encode_text(categories), atol=1e-3, rtol=0)
    assert len(seen) == num_train
    # Targets sampled at pixel centres agree with the full-resolution id map.
    rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    uv = semantics.pixel_uv(rows.reshape(-1), cols.reshape(-1))
    clip_target, clip_valid, mask_ids, dino_target = semantics.sample(uv, torch.full((H * W,), 0.2))
    assert mask_ids.tolist() == semantics.mask_ids.reshape(-1).tolist()
    assert clip_target.shape == (H * W, 16) and dino_target.shape == (H * W, 4)
    assert bool(clip_valid[mask_ids >= 0].all())
    # Eval batches and the fixed eval loader get semantics too.
    _, batch = datamanager.next_eval(0)
    np.testing.assert_array_equal(instance_ids_of(batch["semantics"]), maps[batch["semantics"].stem])
    for _, batch in datamanager.fixed_indices_eval_dataloader:
        np.testing.assert_array_equal(instance_ids_of(batch["semantics"]), maps[batch["semantics"].stem])


def test_downscaled_images_get_nearest_resized_masks(scene):
    root, maps = scene
    datamanager = make_datamanager(root, camera_res_scale_factor=0.5)
    _, batch = datamanager.next_train(0)
    semantics = batch["semantics"]
    assert tuple(batch["image"].shape[:2]) == (12, 16)
    # Pixel (i, j) of the 12×16 image has its centre at full-res coordinates (2i + 1, 2j + 1): cell (2i+1, 2j+1).
    np.testing.assert_array_equal(instance_ids_of(semantics), maps[semantics.stem][1::2, 1::2])


def test_missing_view(scene, tmp_path):
    root, maps = scene
    manifest_path = root / "ilov3splat_cache" / "manifest.json"
    original = manifest_path.read_text()
    manifest = json.loads(original)
    del manifest["views"]["frame_00004"]
    try:
        manifest_path.write_text(json.dumps(manifest))
        with pytest.raises(CacheNotFoundError) as err:
            make_datamanager(root)
        message = str(err.value)
        assert "'frame_00004'" in message and f"ilov3splat-oracle-cache --data {root}" in message
        assert "\n" not in message
        # Without require_semantics that view trains RGB only; the others keep their semantics.
        datamanager = make_datamanager(root, require_semantics=False)
        stems = [Path(f).stem for f in datamanager.train_dataset._dataparser_outputs.image_filenames]
        index = stems.index("frame_00004")
        assert datamanager.semantic_keys["train"][index] is None
        with_semantics = 0
        for step in range(len(stems)):
            _, batch = datamanager.next_train(step)
            has = "semantics" in batch
            assert has == (int(batch["image_idx"]) != index)
            with_semantics += has
        assert with_semantics == len(stems) - 1
    finally:
        manifest_path.write_text(original)


def test_no_cache(tmp_path):
    make_scene(tmp_path)
    with pytest.raises(CacheNotFoundError) as err:
        make_datamanager(tmp_path)
    assert "ilov3splat_cache/manifest.json" in str(err.value) and "ilov3splat-preprocess --data" in str(err.value)
    datamanager = make_datamanager(tmp_path, require_semantics=False)
    _, batch = datamanager.next_train(0)
    assert "semantics" not in batch


def test_size_mismatch(tmp_path):
    make_scene(tmp_path)
    writer = CacheWriter(
        tmp_path,
        "preprocess",
        {"masks": {}, "clip": {}},
        TextEncoderSpec.make("clip", 4, "test", pretrained="", random_weights_seed=None),
    )
    for i in range(NUM_VIEWS):
        writer.write_view("masks", f"frame_{i:05d}", np.zeros((24, 24), np.int16))  # square: wrong aspect
        writer.write_view("clip", f"frame_{i:05d}", np.eye(4)[:1])
    writer.finalize()
    with pytest.raises(CacheError) as err:
        make_datamanager(tmp_path)
    message = str(err.value)
    assert "semantic cache is 24x24 but image" in message and "is 24x32" in message
    assert f"ilov3splat-preprocess --data {tmp_path}" in message


def test_sizes_compatible():
    assert sizes_compatible((1080, 1920), (540, 960)) and sizes_compatible((1080, 1440), (267, 356))  # floor /4.05
    assert sizes_compatible((24, 32), (24, 32)) and not sizes_compatible((24, 24), (24, 32))
    assert not sizes_compatible((1080, 1920), (600, 960))


def test_synthetic_scene_end_to_end(small_scene):
    """The synthetic generator's scene -> oracle cache -> data manager: masks match the ground-truth instances."""
    from ilov3splat_ns.formats.ground_truth import load_ground_truth

    cache_dir_name = "test_datamanager_oracle_cache"  # the session scene is shared: keep out of the default name
    build_oracle_cache(
        OracleCacheConfig(
            data=small_scene,
            clip_dim=16,
            dino_dim=4,
            pyramid_grid_long_side=8,
            dino_long_side=8,
            cache_dir_name=cache_dir_name,
            background_mask=False,
        )
    )
    gt = load_ground_truth(small_scene, require_points=False)
    datamanager = make_datamanager(small_scene, cache_dir_name=cache_dir_name)
    encoder = build_text_encoder(SemanticCache.open(small_scene, cache_dir_name).text_encoder)
    for step in range(3):
        _, batch = datamanager.next_train(step)
        semantics = batch["semantics"]
        np.testing.assert_array_equal(instance_ids_of(semantics), gt.instance_map(semantics.stem))
        categories = [gt.instance_categories[i] for i in semantics.view.metadata["instance_ids"]]
        torch.testing.assert_close(semantics.mask_embeddings, encoder.encode_text(categories), atol=1e-3, rtol=0)


def test_langsplat_features(tmp_path):
    """langsplat_features=True reads SCENE/language_features/ (LangSplat's layout) instead of our cache."""
    maps = make_scene(tmp_path)
    folder = tmp_path / "language_features"
    folder.mkdir()
    rng = np.random.default_rng(0)
    features = {}
    for stem, instance_map in maps.items():
        ids = [i for i in np.unique(instance_map) if i != 0]
        seg = -np.ones((4, H, W), dtype=np.float32)
        seg[0, :, :] = 0  # default, s, m: one whole-image mask each -> ids 0, 1, 2 after LangSplat's level offsets
        seg[1, :, :] = 1
        seg[2, :, :] = 2
        for k, instance_id in enumerate(ids):
            seg[3][instance_map == instance_id] = 3 + k
        rows = rng.normal(size=(3 + len(ids), 16))
        features[stem] = (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32)
        np.save(folder / f"{stem}_s.npy", seg)
        np.save(folder / f"{stem}_f.npy", features[stem])
    with pytest.raises(CacheNotFoundError):  # our cache is absent and LangSplat's is not asked for
        make_datamanager(tmp_path)
    datamanager = make_datamanager(tmp_path, langsplat_features=True)
    for step in range(3):
        _, batch = datamanager.next_train(step)
        semantics = batch["semantics"]
        instance_map = maps[semantics.stem]
        ids = np.asarray([0] + [i for i in np.unique(instance_map) if i != 0])
        np.testing.assert_array_equal(ids[semantics.mask_ids.numpy() + 1], instance_map)
        torch.testing.assert_close(semantics.mask_embeddings, torch.from_numpy(features[semantics.stem][3:]))
