"""ilov3splat-preprocess: SAM/CLIP/DINO semantic cache on a 10-view 64×48 synthetic scene with the test-only tiny
random-weight models (and, once, the real CLIP ViT-B-32 / DINOv2 ViT-S/14 architectures with random weights).

Checked: the layout read back by SemanticCache and the data manager; resume after an interruption gives the same
files bitwise; changing a CLIP setting recomputes clip + pyramid only; bad inputs and missing weights fail with
one line; and the building blocks (whole-level predictor, mask NMS, painting, crops, tiles, PCA, dense DINO
tokens) against hand-computed or reference values. Nothing downloads (random weights, --no-download, empty
TORCH_HOME / HF caches)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from cache_snapshots import STAGES, cache_files
from PIL import Image
from tiny_models import tiny_config, tiny_test_dino

from ilov3splat_ns.encoders.clip import ClipError, build_clip, clip_text_encoder_spec, resolve_clip_weights
from ilov3splat_ns.encoders.registry import build_text_encoder
from ilov3splat_ns.encoders.weights import MissingWeightsError, WeightsError
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats.cache_layout import CacheNotFoundError, grid_shape
from ilov3splat_ns.formats.cache_reader import SemanticCache
from ilov3splat_ns.preprocess.cli import entrypoint, preprocess_scene, scene_views
from ilov3splat_ns.preprocess.clip_embeddings import (
    iter_tile_crops,
    mask_boxes,
    mask_crops,
    pyramid_scales,
    tile_boxes,
)
from ilov3splat_ns.preprocess.dino_features import CovarianceAccumulator, DinoPca, dino_grid, pca_fit_indices
from ilov3splat_ns.preprocess.models import (
    PreprocessError,
    _timm_patch_tokens,
    build_dino,
    build_sam,
    resolve_sam_checkpoint,
)
from ilov3splat_ns.preprocess.sam_masks import _whole_level_predictor_class, mask_nms, paint_masks
from ilov3splat_ns.preprocess.stages import PreprocessWarning


@pytest.fixture(scope="module")
def base_scene(tmp_path_factory) -> Path:
    from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene

    out = tmp_path_factory.mktemp("pre") / "scene"
    generate_scene(SyntheticSceneConfig(num_views=10, width=64, height=48), out)
    return out


@pytest.fixture
def scene(base_scene, tmp_path) -> Path:
    """A private copy of the 10-view scene (without any cache)."""
    return Path(shutil.copytree(base_scene, tmp_path / "scene"))


@pytest.fixture(scope="module")
def built(base_scene, tmp_path_factory):
    """The scene preprocessed once with the tiny models, and its report."""
    scene = Path(shutil.copytree(base_scene, tmp_path_factory.mktemp("built") / "scene"))
    return scene, preprocess_scene(tiny_config(scene))


# --------------------------------------------------------------------------------------------------------------
# Whole scene


def test_cache_layout_and_read_back(built):
    scene, report = built
    cache = SemanticCache.open(scene)
    stems = [f"frame_{i:05d}" for i in range(10)]
    assert cache.stems == stems and cache.producer == "preprocess" and not cache.synthetic
    assert report.computed == {s: 10 for s in STAGES} and report.reused == {s: 0 for s in STAGES}
    manifest = json.loads((scene / "ilov3splat_cache" / "manifest.json").read_text())
    assert manifest["producer_info"]["random_weights"] is True
    assert "for tests/timing only" in manifest["producer_info"]["note"]
    assert manifest["stages"]["masks"]["config"]["random_weights"] is True
    assert cache.clip_dim == 64 and cache.dino_dim == 16
    assert cache.pyramid_scales == (0.05, 0.275, 0.5)
    for stem in stems:
        view = cache.view(stem)
        assert view.masks.shape == (48, 64) and view.masks.dtype == np.int16
        k = int(view.clip.shape[0])
        assert k == cache.views[stem]["num_masks"] and k >= 2
        ids = np.unique(np.asarray(view.masks))
        # every id 0..K-1 is visible (>= mask_min_visible_pixels pixels), -1 elsewhere
        assert set(ids) <= set(range(-1, k)) and set(range(k)) <= set(ids)
        assert min(np.bincount(np.asarray(view.masks)[np.asarray(view.masks) >= 0])) >= 4
        assert view.clip.dtype == np.float16
        np.testing.assert_allclose(np.linalg.norm(np.asarray(view.clip, np.float32), axis=1), 1, atol=2e-3)
        # pyramid on the 8-long-side grid: 6 x 8 for 64x48
        assert view.pyramid.shape == (3, 6, 8, 64) and view.pyramid.dtype == np.float16
        np.testing.assert_allclose(np.linalg.norm(np.asarray(view.pyramid, np.float32), axis=-1), 1, atol=2e-3)
        # DINO: short side 48 -> 56 px = 4 patches, long side 64 * 56/48 = 74.7 px -> 5 patches
        assert view.dino.shape == (4, 5, 16) and view.dino.dtype == np.float16


def test_cache_records_the_matching_text_encoder(built):
    """The manifest names the text tower of the CLIP that embedded the crops; built from that record alone, it is
    the same open_clip model (same random weights here) as the image encoder's."""
    scene, _ = built
    spec = SemanticCache.open(scene).text_encoder
    assert (spec.kind, spec.dim, spec.model, spec.setting("random_weights_seed")) == ("clip", 64, "tiny-test", 0)
    encoder = build_text_encoder(spec)
    image_tower = build_clip("tiny-test", "", None, True, 0, torch.device("cpu")).model
    for name, value in image_tower.state_dict().items():
        torch.testing.assert_close(encoder.model.state_dict()[name], value, rtol=0, atol=0)
    embeddings = encoder.encode_text(["red ball", "a mug"])
    assert embeddings.shape == (2, 64)
    torch.testing.assert_close(embeddings.norm(dim=-1), torch.ones(2))
    # real weights record the tag (portable) or the checkpoint's absolute path
    assert clip_text_encoder_spec("ViT-B-16", "laion2b_s34b_b88k", False, 0).to_json() == {
        "kind": "clip", "dim": 512, "model": "ViT-B-16", "pretrained": "laion2b_s34b_b88k", "random_weights_seed": None
    }  # fmt: skip


def test_cached_rows_match_direct_recomputation(built):
    """Row k of clip is the crop of mask k, tile (s, i, j) the tile at that cell, dino the scene-PCA projection."""
    scene, _ = built
    view = SemanticCache.open(scene).view("frame_00005")
    image = torch.from_numpy(np.array(Image.open(scene / "images" / "frame_00005.png").convert("RGB")))
    image = image.permute(2, 0, 1).float() / 255
    clip = build_clip("tiny-test", "", None, True, 0, torch.device("cpu"))  # the run's seed: same weights
    id_map = torch.from_numpy(np.asarray(view.masks).astype(np.int64))
    k = int(view.clip.shape[0]) - 1
    crop = mask_crops(image, id_map, [k], mask_boxes(id_map, k + 1), 64, 0.0)
    np.testing.assert_allclose(clip.encode(crop)[0].numpy(), np.asarray(view.clip[k], np.float32), atol=2e-3)
    boxes = tile_boxes(48, 64, (0.05, 0.275, 0.5), (6, 8)).reshape(3, 6, 8, 4)
    tile = next(iter_tile_crops(image, boxes[2, 1, 7][None], 64, 0.0, 1))
    np.testing.assert_allclose(clip.encode(tile)[0].numpy(), np.asarray(view.pyramid[2, 1, 7], np.float32), atol=2e-3)
    dino = build_dino("tiny-test", None, None, True, 0, torch.device("cpu"))
    with np.load(scene / "ilov3splat_cache" / "dino" / "_pca.npz") as data:
        pca = DinoPca(data["mean"], data["components"], float(data["scale"]), int(data["num_samples"]))
    np.testing.assert_allclose(
        pca.project(dino.features(image, (4, 5))), np.asarray(view.dino, np.float32), atol=2e-3, rtol=2e-3
    )


def test_dino_scene_pca_projection(built):
    """Scene PCA: the fit views' projected features are centred with unit mean squared norm (float16 tolerance)."""
    scene, _ = built
    cache = SemanticCache.open(scene)
    with np.load(scene / "ilov3splat_cache" / "dino" / "_pca.npz") as pca:
        fit_views = list(pca["views"])
        assert fit_views == ["frame_00000", "frame_00003", "frame_00006", "frame_00009"]  # 4 evenly spaced
    feats = np.concatenate([np.asarray(cache.view(s).dino, np.float64).reshape(-1, 16) for s in fit_views])
    np.testing.assert_allclose(feats.mean(axis=0), 0, atol=2e-3)
    assert abs((feats**2).sum(axis=1).mean() - 1.0) < 5e-3
    # principal components are uncorrelated with decreasing variance
    cov = np.cov(feats.T, bias=True)
    np.testing.assert_allclose(cov - np.diag(np.diag(cov)), 0, atol=2e-3)
    assert np.all(np.diff(np.diag(cov)) <= 1e-4)


def test_data_manager_reads_the_cache(built):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from ilov3splat_ns.data.datamanager import Ilov3SplatDataManagerConfig

    scene, _ = built
    datamanager = Ilov3SplatDataManagerConfig(
        dataparser=NerfstudioDataParserConfig(data=scene, downscale_factor=1),
        cache_images="gpu",
    ).setup(device="cpu", test_mode="val")
    _, batch = datamanager.next_train(0)
    semantics = batch["semantics"]
    view = SemanticCache.open(scene).view(semantics.stem)
    assert tuple(semantics.mask_ids.shape) == tuple(batch["image"].shape[:2]) == (48, 64)
    np.testing.assert_array_equal(semantics.mask_ids.numpy(), np.asarray(view.masks))
    torch.testing.assert_close(semantics.mask_embeddings, torch.from_numpy(np.asarray(view.clip, np.float32)))


def test_resume_after_interruption_is_bitwise_identical(built, scene):
    reference_scene, _ = built

    def crash_after_three(index, stem):
        if index == 2:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        preprocess_scene(tiny_config(scene), after_view=crash_after_three)
    with pytest.raises(CacheNotFoundError, match="unfinished build"):
        SemanticCache.open(scene)
    assert sorted(p.stem for p in (scene / "ilov3splat_cache" / "masks").glob("*.npy")) == [
        "frame_00000",
        "frame_00001",
        "frame_00002",
    ]
    report = preprocess_scene(tiny_config(scene))
    assert report.computed == {s: 7 for s in STAGES} and report.reused == {s: 3 for s in STAGES}
    assert cache_files(scene) == cache_files(reference_scene)
    a = json.loads((scene / "ilov3splat_cache" / "manifest.json").read_text())
    b = json.loads((reference_scene / "ilov3splat_cache" / "manifest.json").read_text())
    assert a["stages"] == b["stages"] and a["views"] == b["views"]
    # a finished cache: the rerun loads no model and computes nothing
    again = preprocess_scene(tiny_config(scene))
    assert again.computed == {s: 0 for s in STAGES} and again.models_loaded == []


@pytest.mark.slow
def test_shards_in_parallel_equal_one_run(built, base_scene, tmp_path_factory):
    """--jobs 2 (two spawned --shard processes, then finalize) writes bitwise the files of one sequential run; a
    finalize before every shard is done says what is missing, and a shard alone writes no manifest."""
    from tiny_models import register

    reference, _ = built
    scene = Path(shutil.copytree(base_scene, tmp_path_factory.mktemp("sharded") / "scene"))
    report = preprocess_scene(tiny_config(scene, jobs=2), shard_initializer=register)
    assert report.cache is not None and report.computed == {s: 0 for s in STAGES}  # the shards computed them
    assert cache_files(scene) == cache_files(reference)

    scene = Path(shutil.copytree(base_scene, tmp_path_factory.mktemp("by_hand") / "scene"))
    first = preprocess_scene(tiny_config(scene, shard="0/2"))
    assert first.cache is None and first.computed["masks"] == 5
    assert not (scene / "ilov3splat_cache" / "manifest.json").exists()
    with pytest.raises(
        PreprocessError, match=r"--finalize-only: 20 \(view, stage\) files are missing \(masks 5, clip 5"
    ):
        preprocess_scene(tiny_config(scene, finalize_only=True))
    preprocess_scene(tiny_config(scene, shard="1/2"))
    assert preprocess_scene(tiny_config(scene, finalize_only=True)).cache.stems == reference_stems(reference)
    assert cache_files(scene) == cache_files(reference)
    with pytest.raises(PreprocessError, match=r"--shard '2/x': use i/n"):
        preprocess_scene(tiny_config(scene, shard="2/x"))


def reference_stems(scene: Path) -> list:
    return SemanticCache.open(scene).stems


def test_changed_clip_setting_recomputes_clip_and_pyramid_only(built, scene):
    shutil.copytree(built[0] / "ilov3splat_cache", scene / "ilov3splat_cache")
    root = scene / "ilov3splat_cache"
    before = {s: {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (root / s).glob("*.npy")} for s in STAGES}
    report = preprocess_scene(tiny_config(scene, clip_background="grey", overwrite=True))
    assert report.computed == {"masks": 0, "clip": 10, "pyramid": 10, "dino": 0}
    assert report.models_loaded == ["clip"]  # SAM and DINO were never built
    after = {s: {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (root / s).glob("*.npy")} for s in STAGES}
    assert after["masks"] == before["masks"] and after["dino"] == before["dino"]  # untouched files
    for stage in ("clip", "pyramid"):
        assert all(
            after[stage][n][1] != before[stage][n][1] for n in before[stage] if np.load(root / stage / n).size > 0
        )
    # and a DINO setting recomputes dino only
    report = preprocess_scene(tiny_config(scene, clip_background="grey", dino_short_side=84, overwrite=True))
    assert report.computed == {"masks": 0, "clip": 0, "pyramid": 0, "dino": 10} and report.models_loaded == ["dino"]
    assert SemanticCache.open(scene).view("frame_00000").dino.shape == (6, 8, 16)  # 48 -> 84 px = 6 patches


def test_per_view_pca_and_optional_stages(scene):
    report = preprocess_scene(tiny_config(scene, pyramid=False, dino_pca="view"))
    cache = report.cache
    assert set(cache.stages) == {"masks", "clip", "dino"} and cache.pyramid_scales is None
    assert not (scene / "ilov3splat_cache" / "dino" / "_pca.npz").exists()
    for stem in cache.stems[:3]:
        dino = np.asarray(cache.view(stem).dino, np.float64).reshape(-1, 16)
        np.testing.assert_allclose(dino.mean(axis=0), 0, atol=2e-3)  # each view centred on its own mean
        assert abs((dino**2).sum(axis=1).mean() - 1.0) < 5e-3


@pytest.mark.slow
def test_real_architectures_with_random_weights(tmp_path, base_scene):
    """open_clip ViT-B-32 (pretrained=None) and timm DINOv2 ViT-S/14 shapes, on one image of an images/ folder."""
    scene = tmp_path / "one"
    (scene / "images").mkdir(parents=True)
    shutil.copy(base_scene / "images" / "frame_00000.png", scene / "images" / "frame_00000.png")
    report = preprocess_scene(
        tiny_config(
            scene,
            clip_model="ViT-B-32",
            dino_model="dinov2_vits14",
            mask_min_visible_pixels=60,
            pyramid_num_scales=2,
            pyramid_grid_long_side=3,
        )
    )
    view = report.cache.view("frame_00000")
    assert report.cache.clip_dim == 512 and view.clip.shape[1] == 512 and view.clip.shape[0] >= 1
    assert view.pyramid.shape == (2, 2, 3, 512) and view.dino.shape == (4, 5, 16)


# --------------------------------------------------------------------------------------------------------------
# Bad inputs


def test_unreadable_image(scene):
    (scene / "images" / "frame_00004.png").write_bytes(b"not a png")
    with pytest.raises(PreprocessError, match=r"frame_00004\.png: cannot read image"):
        preprocess_scene(tiny_config(scene, dino=False))
    # the four views before it are on disk and are kept by the next run
    assert len(list((scene / "ilov3splat_cache" / "masks").glob("*.npy"))) == 4


def test_missing_folder_and_images(tmp_path):
    with pytest.raises(PreprocessError, match="no such folder"):
        preprocess_scene(tiny_config(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(PreprocessError, match="neither transforms.json nor an images/ folder"):
        preprocess_scene(tiny_config(tmp_path / "empty"))
    (tmp_path / "empty" / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "images/a.png"}]}))
    with pytest.raises(PreprocessError, match=r"a\.png: image not found"):
        preprocess_scene(tiny_config(tmp_path / "empty"))


def test_duplicate_stems(tmp_path):
    (tmp_path / "images").mkdir()
    for name in ("a.png", "a.jpg"):
        Image.new("RGB", (8, 8)).save(tmp_path / "images" / name)
    with pytest.raises(PreprocessError, match="same name"):
        scene_views(tmp_path)


def test_views_of_different_sizes(tmp_path, base_scene):
    """Each view is processed at its own size; the pyramid grid follows each view's aspect."""
    (tmp_path / "images").mkdir()
    image = Image.open(base_scene / "images" / "frame_00001.png")
    image.save(tmp_path / "images" / "a_landscape.png")
    image.transpose(Image.Transpose.ROTATE_90).save(tmp_path / "images" / "b_portrait.png")
    image.resize((40, 30)).save(tmp_path / "images" / "c_small.png")
    cache = preprocess_scene(tiny_config(tmp_path, dino_pca_views=3)).cache
    assert [cache.view_size(s) for s in cache.stems] == [(48, 64), (64, 48), (30, 40)]
    assert [cache.view(s).pyramid.shape[1:3] for s in cache.stems] == [(6, 8), (8, 6), (6, 8)]
    assert [cache.view(s).dino.shape[:2] for s in cache.stems] == [(4, 5), (5, 4), (4, 5)]


def test_max_height_downscales(tmp_path, base_scene):
    (tmp_path / "images").mkdir()
    shutil.copy(base_scene / "images" / "frame_00000.png", tmp_path / "images" / "frame_00000.png")
    cache = preprocess_scene(tiny_config(tmp_path, max_height=24, dino=False, pyramid=False)).cache
    assert cache.view_size("frame_00000") == (24, 32)


def test_empty_mask_set_writes_all_minus_one(scene):
    with pytest.warns(PreprocessWarning, match="no SAM mask survived"):
        report = preprocess_scene(tiny_config(scene, sam_pred_iou_thresh=1.0, dino=False))
    assert len(report.warnings) == 10
    view = report.cache.view("frame_00000")
    assert view.clip.shape == (0, 64) and report.cache.views["frame_00000"]["num_masks"] == 0
    assert np.all(np.asarray(view.masks) == -1)


def test_missing_weights_are_one_line_errors(tmp_path, scene, monkeypatch, capsys):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))  # empty: no checkpoint anywhere
    real = dict(
        random_weights=False,
        sam_model_type="vit_b",
        clip_model="ViT-B-16",
        dino_model="dinov2_vits14",
        download=False,
        clip_cache_dir=tmp_path / "hf",
    )
    with pytest.raises(MissingWeightsError) as err:
        preprocess_scene(tiny_config(scene, **real))
    message = str(err.value)
    assert "\n" not in message and "sam_vit_b_01ec64.pth" in message and "--sam-checkpoint" in message
    assert str(tmp_path / "torch_home") in message and "https://dl.fbaipublicfiles.com" in message
    with pytest.raises(MissingWeightsError, match="SAM vit_b checkpoint not found at /nonexistent/sam.pth"):
        preprocess_scene(tiny_config(scene, **real, sam_checkpoint="/nonexistent/sam.pth"))
    fake = tmp_path / "sam.pth"
    fake.write_bytes(b"x")  # resolving only checks presence; CLIP is resolved before any model is built
    with pytest.raises(MissingWeightsError, match=r"open_clip weights ViT-B-16/laion2b_s34b_b88k .*--clip-pretrained"):
        preprocess_scene(tiny_config(scene, **real, sam_checkpoint=str(fake)))
    with pytest.raises(MissingWeightsError, match=r"dinov2_vits14_pretrain\.pth.*--dino-weights"):
        preprocess_scene(tiny_config(scene, **real, sam_checkpoint=str(fake), clip_pretrained=str(fake)))
    url = "https://example.invalid/weights/my_sam.pth"
    with pytest.raises(MissingWeightsError, match=r"checkpoints/my_sam\.pth \(--no-download\): download https://ex"):
        resolve_sam_checkpoint("vit_b", url, False)  # a URL is cached under its file name
    with pytest.raises(WeightsError, match="cannot read the SAM vit_b checkpoint"):
        build_sam("vit_b", fake, False, 0, torch.device("cpu"))
    with pytest.raises(PreprocessError, match="registered without weights"):
        resolve_sam_checkpoint("tiny-test", None, False)
    with pytest.raises(PreprocessError, match="needs the mobile_sam package"):
        resolve_sam_checkpoint("mobile_sam", None, False)
    with pytest.raises(ClipError, match="neither a file nor a tag"):
        resolve_clip_weights("ViT-B-16", "no_such_tag", None, False)
    # the CLI: one line on stderr, exit code 2, no traceback
    with pytest.raises(SystemExit) as exit_info:
        entrypoint(
            ["--data", str(scene), "--sam-model-type", "vit_b", "--no-download", "--device", "cpu", "--no-progress"]
        )
    assert exit_info.value.code == 2
    stderr = capsys.readouterr().err.strip()
    assert stderr.count("\n") == 0 and stderr.startswith("error: SAM vit_b checkpoint not found")
    assert "Traceback" not in stderr


def test_cli_with_random_weights(scene, capsys):
    entrypoint(
        [
            "--data",
            str(scene),
            "--random-weights",
            "--device",
            "cpu",
            "--no-progress",
            "--sam-model-type",
            "tiny-test",
            "--clip-model",
            "tiny-test",
            "--dino-model",
            "tiny-test",
            "--sam-points-per-side",
            "4",
            "--sam-pred-iou-thresh",
            "0",
            "--sam-stability-score-thresh",
            "0",
            "--sam-crop-n-layers",
            "0",
            "--sam-min-mask-region-area",
            "0",
            "--mask-nms-score-thresh",
            "-1",
            "--pyramid-num-scales",
            "2",
            "--pyramid-grid-long-side",
            "4",
            "--dino-short-side",
            "28",
        ]
    )
    out = capsys.readouterr().out
    assert "RANDOM WEIGHTS" in out and "10 views" in out and "masks 10 new / 0 kept" in out
    assert SemanticCache.open(scene).view("frame_00002").dino.shape == (2, 3, 16)


def test_bad_settings(scene):
    with pytest.raises(PreprocessError, match="--pyramid-max-scale"):
        preprocess_scene(tiny_config(scene, pyramid_min_scale=0.5, pyramid_max_scale=0.1))
    with pytest.raises(PreprocessError, match="--dino-dim 40: tiny-test features have only 32"):
        preprocess_scene(tiny_config(scene, dino_dim=40))
    with pytest.raises(Ilov3SplatError, match="exists with --random-weights only|without weights"):
        preprocess_scene(tiny_config(scene, random_weights=False))


# --------------------------------------------------------------------------------------------------------------
# Building blocks


def test_whole_level_predictor_keeps_output_two():
    from segment_anything import SamPredictor

    sam = build_sam("tiny-test", None, True, 0, torch.device("cpu"))
    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    plain, whole = SamPredictor(sam), _whole_level_predictor_class()(sam)
    plain.set_image(image)
    whole.set_image(image)
    points = torch.tensor([[[100.0, 80.0]], [[30.0, 20.0]]])
    labels = torch.ones(2, 1, dtype=torch.int)
    m3, iou3, _ = plain.predict_torch(points, labels, multimask_output=True, return_logits=True)
    m1, iou1, _ = whole.predict_torch(points, labels, multimask_output=True, return_logits=True)
    assert m3.shape[1] == 3 and m1.shape[1] == 1
    torch.testing.assert_close(m1[:, 0], m3[:, 2])
    torch.testing.assert_close(iou1[:, 0], iou3[:, 2])


def box_mask(y0, y1, x0, x1, shape=(20, 20)):
    mask = np.zeros(shape, dtype=bool)
    mask[y0:y1, x0:x1] = True
    return mask


def test_mask_nms_rules():
    big = box_mask(0, 20, 0, 20)  # 400 px
    part = box_mask(2, 6, 2, 7)  # 20 px, fully inside big, covers 5 % of it
    near_dup = box_mask(10, 20, 0, 20)  # 200 px
    dup = box_mask(10, 20, 0, 19)  # 190 px, IoU 0.95 with near_dup
    low = box_mask(0, 3, 15, 20)
    masks = torch.from_numpy(np.stack([big, part, near_dup, dup, low]))
    # near_dup and dup are themselves parts of big; with containment off, IoU and score decide
    scores = torch.tensor([0.9, 0.95, 0.85, 0.8, 0.5])
    keep = mask_nms(masks, scores, iou_thresh=0.8, score_thresh=0.7, inner_thresh=1.0)
    assert keep.tolist() == [1, 0, 2]  # by decreasing score; dup (IoU .95 with a better one) and low dropped
    keep = mask_nms(masks, scores, iou_thresh=0.8, score_thresh=0.7, inner_thresh=0.5)
    # part (despite its top score) and dup (47.5 % of big) are parts of big; near_dup covers exactly 50 % of big,
    # not less, so it is no part
    assert keep.tolist() == [0, 2]
    # no mask above the score threshold: the min_keep best become eligible (LangSplat's fallback)
    keep = mask_nms(masks[[2, 4]], torch.tensor([0.3, 0.2]), score_thresh=0.7, min_keep=1)
    assert keep.tolist() == [0]
    assert mask_nms(torch.zeros(0, 4, 4, dtype=torch.bool), torch.zeros(0)).numel() == 0


def test_paint_masks_larger_first():
    big = box_mask(0, 10, 0, 10, (10, 12))
    small = box_mask(2, 4, 2, 4, (10, 12))
    hidden = box_mask(2, 4, 2, 3, (10, 12))  # 2 px on the left half of small
    side = box_mask(0, 10, 10, 12, (10, 12))
    covered = box_mask(5, 7, 5, 7, (10, 12))  # 4 px, like small (tie broken by input order)
    tiny = box_mask(5, 6, 5, 6, (10, 12))  # 1 px on covered
    masks = np.stack([small, big, side, hidden, covered, tiny])
    ids = paint_masks(masks, np.ones(6), min_visible_pixels=1)
    expected = np.full((10, 12), -1)
    expected[big] = 0  # largest first: id 0
    expected[side] = 1  # 20 px
    expected[small] = 2  # 4 px, input index 0: before `covered` (equal area and score)
    expected[covered] = 3  # 4 px (3 visible)
    expected[hidden] = 4  # 2 px, on top of small
    expected[tiny] = 5
    np.testing.assert_array_equal(ids, expected)
    # masks left with fewer visible pixels than the minimum (small: 2, hidden: 2, tiny: 1) are dropped, their
    # pixels go back to the mask underneath, and the ids stay consecutive
    ids = paint_masks(masks, np.ones(6), min_visible_pixels=3)
    expected = np.zeros((10, 12), dtype=int)
    expected[side] = 1
    expected[covered] = 2  # now 4 visible pixels
    np.testing.assert_array_equal(ids, expected)
    # ties in area are broken by score
    ids = paint_masks(np.stack([small, covered]), np.array([0.1, 0.9]))
    assert ids[2, 2] == 1 and ids[5, 5] == 0
    assert paint_masks(np.zeros((0, 3, 4), bool), np.zeros(0)).tolist() == [[-1] * 4] * 3


def test_mask_boxes_and_crops():
    id_map = torch.full((6, 8), -1)
    id_map[1:3, 2:6] = 0  # 2 x 4 box
    id_map[4, 7] = 1
    id_map[5, 0] = 1
    boxes = mask_boxes(id_map, 2)
    assert boxes.tolist() == [[1, 2, 3, 6], [4, 0, 6, 8]]
    image = torch.zeros(3, 6, 8)
    image[0] = 0.8  # red everywhere: only mask pixels survive
    crops = mask_crops(image, id_map, [0], boxes, size=4, background=0.0)
    # the 2 x 4 crop is padded to 4 x 4 (one background row above and below); size 4 = no resampling
    expected = torch.zeros(1, 3, 4, 4)
    expected[0, 0, 1:3] = 0.8
    torch.testing.assert_close(crops, expected)
    grey = mask_crops(image, id_map, [0], boxes, size=4, background=0.5)
    assert float(grey[0, 1, 0, 0]) == 0.5 and float(grey[0, 0, 1, 1]) == pytest.approx(0.8)


def test_tiles_grid_and_background():
    assert pyramid_scales(10, 0.05, 0.5) == (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
    assert grid_shape(1080, 1920, 32) == (18, 32) and grid_shape(48, 64, 8) == (6, 8)
    boxes = tile_boxes(40, 80, (0.5,), (2, 4))
    # centres ((j + .5) * 20, (i + .5) * 20), side 0.5 * 40 = 20
    assert boxes.reshape(2, 4, 4)[1, 2].tolist() == [40.0, 20.0, 60.0, 40.0]
    image = torch.full((3, 40, 80), 0.7)
    big = tile_boxes(40, 80, (1.0,), (2, 4))
    tiles = next(iter_tile_crops(image, big, size=8, background=0.0, batch_size=8)).reshape(2, 4, 3, 8, 8)
    # tile (0, 0) is the square [-10, 30) x [-10, 30): its top-left quarter-ish lies outside the image
    corner = tiles[0, 0, 0]
    assert float(corner[0, 0]) == 0.0 and float(corner[7, 7]) == pytest.approx(0.7)
    assert float(corner[4:, 4:].min()) == pytest.approx(0.7)  # rows/cols >= 4 sample y, x >= 10 > 0: inside
    grey = next(iter_tile_crops(image, big, size=8, background=0.5, batch_size=8))
    assert float(grey[0, 0, 0, 0]) == pytest.approx(0.5)


def test_covariance_pca_matches_svd():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(500, 6)) @ rng.normal(size=(6, 6)) + rng.normal(size=6)
    accumulator = CovarianceAccumulator(6)
    for chunk in np.array_split(data, 7):  # streaming == one shot
        accumulator.add(torch.from_numpy(chunk).float())
    pca = accumulator.fit(3)
    centred = data - data.mean(axis=0)
    _, singular, vt = np.linalg.svd(centred, full_matrices=False)
    for k in range(3):
        assert abs(abs(float(pca.components[:, k] @ vt[k])) - 1) < 1e-5
        assert pca.components[np.abs(pca.components[:, k]).argmax(), k] > 0  # sign rule
    projected = pca.project(torch.from_numpy(data).float()).astype(np.float64)
    assert abs((projected**2).sum(axis=1).mean() - 1) < 1e-5
    np.testing.assert_allclose(
        np.var(projected, axis=0) / np.var(projected, axis=0).sum(),
        singular[:3] ** 2 / (singular[:3] ** 2).sum(),
        rtol=1e-4,
    )
    assert dino_grid(1080, 1920, 518, 14) == (37, 66)  # docs/cache_layout.md's 1080p example
    assert pca_fit_indices(10, 4) == [0, 3, 6, 9] and pca_fit_indices(3, 32) == [0, 1, 2]


def test_pca_file_round_trip(tmp_path):
    pca = DinoPca(np.arange(4.0), np.eye(4)[:, :2], 0.5, 10)
    pca.save(tmp_path / "_pca.npz", "abc", ["v0"])
    loaded = DinoPca.load(tmp_path / "_pca.npz", "abc")
    np.testing.assert_array_equal(loaded.components, pca.components)
    assert DinoPca.load(tmp_path / "_pca.npz", "other") is None and DinoPca.load(tmp_path / "x.npz", "abc") is None


def test_dense_dino_tokens_match_timm_forward():
    """At the model's native grid, the dense path equals timm's own forward_features patch tokens."""
    torch.manual_seed(0)
    vit = tiny_test_dino()
    x = torch.randn(2, 3, 56, 56)
    with torch.no_grad():
        torch.testing.assert_close(_timm_patch_tokens(vit, x), vit.forward_features(x)[:, 1:])
        assert _timm_patch_tokens(vit, torch.randn(1, 3, 42, 70)).shape == (1, 15, 32)  # interpolated 3 x 5


def test_dinov2_checkpoint_loads_into_timm_vit(tmp_path):
    """An official-layout DINOv2 ViT-S/14 state dict (timm key names + mask_token) loads, weights intact."""
    reference = build_dino("dinov2_vits14", None, None, True, 1, torch.device("cpu")).model
    state = dict(reference.state_dict())
    state["mask_token"] = torch.zeros(1, 384)
    torch.save(state, tmp_path / "dinov2_vits14_pretrain.pth")
    loaded = build_dino("dinov2_vits14", tmp_path / "dinov2_vits14_pretrain.pth", None, False, 0, torch.device("cpu"))
    torch.testing.assert_close(loaded.model.pos_embed, reference.pos_embed)
    torch.testing.assert_close(loaded.model.blocks[11].ls2.gamma, reference.blocks[11].ls2.gamma)
    features = loaded.features(torch.rand(3, 48, 64), (2, 3))
    assert features.shape == (2, 3, 384)


HUBCONF = """
import torch
from timm.models.vision_transformer import VisionTransformer

dependencies = ["torch"]


class _FakeDinoV2(VisionTransformer):
    def forward_features(self, x):
        tokens = self.norm(self.blocks(self._pos_embed(self.patch_embed(x))))
        return {"x_norm_patchtokens": tokens[:, 1:]}


def dinov2_vits14(pretrained=True):
    return _FakeDinoV2(img_size=28, patch_size=14, embed_dim=384, depth=1, num_heads=6, num_classes=0)
"""


def test_dino_hub_dir_code_path(tmp_path):
    """--dino-hub-dir builds the model through torch.hub's local source and reads x_norm_patchtokens."""
    (tmp_path / "hubconf.py").write_text(HUBCONF)
    dino = build_dino("dinov2_vits14", None, tmp_path, True, 0, torch.device("cpu"))
    assert dino.kind == "hub" and dino.features(torch.rand(3, 30, 30), (2, 2)).shape == (2, 2, 384)
    with pytest.raises(PreprocessError, match="no hubconf.py there"):
        build_dino("dinov2_vits14", None, tmp_path / "missing", True, 0, torch.device("cpu"))


def test_clip_encoder_outputs_unit_rows():
    encoder = build_clip("tiny-test", "", None, True, 0, torch.device("cpu"))
    out = encoder.encode(torch.rand(5, 3, 64, 64))
    assert out.shape == (5, 64) and torch.allclose(out.norm(dim=1), torch.ones(5), atol=1e-5)
    assert encoder.encode(torch.zeros(0, 3, 64, 64)).shape == (0, 64)
