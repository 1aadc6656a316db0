"""The target sampler (`sample_view_targets`) on known views: mask ids, hybrid CLIP targets and DINO targets at known
pixels in closed form, whichever way the view is read (its memory-mapped files, the host-memory cache, CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from joint_models import make_view

from ilov3splat_ns.data.datamanager import ViewSemantics
from ilov3splat_ns.data.targets import pixel_centers_uv, sample_view_targets
from ilov3splat_ns.data.view_tensors import ViewTensorCache, load_view_tensors, mapped_view_tensors
from ilov3splat_ns.formats.cache_layout import CacheError
from ilov3splat_ns.formats.cache_record import ViewCache
from ilov3splat_ns.formats.npy import memmap_npy

# A view whose features are affine in (u, v, scale): bilinear and linear interpolation reproduce them exactly
# between cell centres (and clamp to the outermost centre beyond), so every target has a closed form.
SCALES = (0.1, 0.3, 0.6)
GH, GW = 4, 5  # pyramid tiles
HD, WD = 3, 6  # DINO cells


def _affine_tile(u, v, s):
    """The (not unit) tile embedding at tile centre (u, v) and scale s."""
    return np.stack([np.ones_like(u), 2.0 * u, -3.0 * v, 4.0 * s], axis=-1)


def _centres(n):
    return (np.arange(n) + 0.5) / n


def affine_view() -> ViewCache:
    """An 8x10 view: mask 0 on the left half of the top rows, mask 1 on the bottom-right quarter, none elsewhere;
    clip rows e0 and e1 of R^4; an affine pyramid at three scales and an affine DINO map [u, v, 1] (float32)."""
    masks = np.full((8, 10), -1, np.int16)
    masks[:4, :5] = 0
    masks[4:, 5:] = 1
    clip = np.eye(4, dtype=np.float32)[:2]
    v, u = np.meshgrid(_centres(GH), _centres(GW), indexing="ij")
    pyramid = np.stack([_affine_tile(u, v, np.full_like(u, s)) for s in SCALES]).astype(np.float32)
    dv, du = np.meshgrid(_centres(HD), _centres(WD), indexing="ij")
    dino = np.stack([du, dv, np.ones_like(du)], axis=-1).astype(np.float32)
    return ViewCache("affine", 8, 10, masks, clip, pyramid, SCALES, dino)


def _clamp_to_centres(x, n):
    return np.clip(x, 0.5 / n, 1 - 0.5 / n)


def _normalize(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def expected_targets(uv: np.ndarray, scale: np.ndarray, mask_weight: float):
    """Closed-form mask ids, CLIP targets, validity and DINO targets of `affine_view` at uv [P, 2], scale [P]."""
    u, v = uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64)
    col, row = np.clip(np.floor(u * 10), 0, 9).astype(int), np.clip(np.floor(v * 8), 0, 7).astype(int)
    mask_ids = affine_view().masks[row, col].astype(np.int64)
    tile = _normalize(_affine_tile(_clamp_to_centres(u, GW), _clamp_to_centres(v, GH), np.clip(scale, 0.1, 0.6)))
    mask = np.eye(4)[np.maximum(mask_ids, 0)]
    combined = np.where((mask_ids >= 0)[:, None], _normalize(mask_weight * mask + (1 - mask_weight) * tile), tile)
    dino = np.stack([_clamp_to_centres(u, WD), _clamp_to_centres(v, HD), np.ones_like(u)], axis=-1)
    return mask_ids, combined, dino


def affine_pixels():
    """Pixels of a 16x20 render (twice the cache's size) with scales inside and outside the cached range."""
    gen = torch.Generator().manual_seed(0)
    rows = torch.cat([torch.tensor([0, 15, 0, 15, 7, 8]), torch.randint(0, 16, (200,), generator=gen)])
    cols = torch.cat([torch.tensor([0, 19, 19, 0, 9, 10]), torch.randint(0, 20, (200,), generator=gen)])
    scale = torch.cat([torch.tensor([0.05, 0.9, 0.3, 0.6, 0.2, 0.45]), torch.rand(200, generator=gen)])
    return pixel_centers_uv(rows, cols, 16, 20), scale, rows, cols


def memory_mapped(view: ViewCache, folder) -> ViewCache:
    """`view` with its arrays written to .npy files and memory-mapped read-only, as the cache opens them."""

    def mapped(name, array):
        np.save(folder / f"{name}.npy", array)
        return memmap_npy(folder / f"{name}.npy")

    return ViewCache(view.stem, view.height, view.width, mapped("masks", view.masks), mapped("clip", view.clip),
                     mapped("pyramid", view.pyramid), view.pyramid_scales, mapped("dino", view.dino),
                     location=str(folder), rebuild_command="ilov3splat-preprocess ...")  # fmt: skip


def _readers(tmp_path):
    return {
        "memory-mapped files": lambda view: memory_mapped(view, tmp_path),
        "host tensors": load_view_tensors,
    }


@pytest.mark.parametrize("num_pixels", [2, 206])  # fewer lookups than table rows (only those rows are read), more
@pytest.mark.parametrize("mask_weight", [0.0, 0.25, 1.0])
@pytest.mark.parametrize("reader", ["memory-mapped files", "host tensors"])
def test_targets_at_known_pixels_are_the_closed_form(tmp_path, reader, mask_weight, num_pixels):
    uv, scale, rows, cols = (t[:num_pixels] for t in affine_pixels())
    view = _readers(tmp_path)[reader](affine_view())
    got = sample_view_targets(view, uv, scale, mask_weight)
    mask_ids, clip_target, dino = expected_targets(uv.numpy(), scale.numpy(), mask_weight)
    # The render is twice the cache: pixel (r, c) lies in cache cell (r // 2, c // 2).
    assert got.mask_ids.tolist() == affine_view().masks[rows // 2, cols // 2].tolist() == mask_ids.tolist()
    assert {-1, 0, 1} <= set(mask_ids.tolist()) or num_pixels == 2
    assert got.clip_valid.all()  # a tile embedding everywhere
    np.testing.assert_allclose(got.clip_target.numpy(), clip_target, rtol=0, atol=2e-6)
    np.testing.assert_allclose(got.dino_target.numpy(), dino, rtol=0, atol=2e-6)
    # Pixel 0 (top-left, scale 0.05 clamped to 0.1): mask 0 and the tile at the first centre, (1, .25, -.375, .4).
    tile0 = _normalize(np.array([1.0, 2 * 0.1, -3 * 0.125, 0.4]))
    if mask_weight == 1.0:
        np.testing.assert_allclose(got.clip_target[0].numpy(), [1, 0, 0, 0], atol=1e-7)
    elif mask_weight == 0.0:
        np.testing.assert_allclose(got.clip_target[0].numpy(), tile0, atol=2e-6)


def test_without_a_scale_the_tile_is_the_mean_of_each_scales_unit_tile(tmp_path):
    uv, _, _, _ = affine_pixels()
    got = sample_view_targets(memory_mapped(affine_view(), tmp_path), uv, None, mask_weight=0.0)
    u, v = _clamp_to_centres(uv[:, 0].double().numpy(), GW), _clamp_to_centres(uv[:, 1].double().numpy(), GH)
    per_scale = [_normalize(_affine_tile(u, v, np.full_like(u, s))) for s in SCALES]
    np.testing.assert_allclose(got.clip_target.numpy(), _normalize(sum(per_scale)), rtol=0, atol=2e-6)


def test_a_pixel_with_neither_mask_nor_tile_is_invalid():
    view = affine_view()
    view.pyramid[:, :2, 2:] = 0  # no tile embeddings over the top-right part, where there is no mask either
    got = sample_view_targets(view, torch.tensor([[0.9, 0.1], [0.1, 0.1]]), torch.tensor([0.3, 0.3]))
    assert got.mask_ids.tolist() == [-1, 0] and got.clip_valid.tolist() == [False, True]
    assert float(got.clip_target[0].abs().max()) == 0.0


def test_memory_mapped_files_are_read_in_place_and_their_ids_checked_as_read(tmp_path):
    view = memory_mapped(affine_view(), tmp_path)
    tensors = mapped_view_tensors(view)
    # No copy: the tensors are the mapped pages (only what the sampler gathers is ever read from the files).
    assert tensors.pyramid.data_ptr() == view.pyramid.ctypes.data and tensors.masks.data_ptr() == view.masks.ctypes.data
    corrupt = np.array(affine_view().masks)
    corrupt[7, 0] = 2  # only masks 0 and 1 exist
    np.save(tmp_path / "corrupt_masks.npy", corrupt)
    view = ViewCache(view.stem, 8, 10, memmap_npy(tmp_path / "corrupt_masks.npy"), view.clip, view.pyramid, SCALES,
                     view.dino, location=str(tmp_path), rebuild_command="ilov3splat-preprocess ...")  # fmt: skip
    ok = sample_view_targets(view, torch.tensor([[0.05, 0.05]]), torch.tensor([0.2]))  # away from the bad cell
    assert ok.mask_ids.tolist() == [0]
    with pytest.raises(CacheError, match=r"mask id 2 of view 'affine' outside -1..1 .*ilov3splat-preprocess"):
        sample_view_targets(view, torch.tensor([[0.05, 0.95]]), torch.tensor([0.2]))


@pytest.mark.parametrize("with_cache", [True, False])
def test_view_semantics_samples_the_closed_form_with_and_without_the_tensor_cache(with_cache):
    cache = ViewTensorCache(max_bytes=1 << 20) if with_cache else None
    semantics = ViewSemantics(affine_view(), 16, 20, tensor_cache=cache)
    uv, scale, rows, cols = affine_pixels()
    got = semantics.sample(semantics.pixel_uv(rows, cols), scale)
    mask_ids, clip_target, dino = expected_targets(uv.numpy(), scale.numpy(), 0.5)
    assert got.mask_ids.tolist() == mask_ids.tolist()
    np.testing.assert_allclose(got.clip_target.numpy(), clip_target, rtol=0, atol=2e-6)
    np.testing.assert_allclose(got.dino_target.numpy(), dino, rtol=0, atol=2e-6)
    # The full-resolution id map follows the same nearest-cell rule.
    assert torch.equal(semantics.mask_ids, torch.from_numpy(affine_view().masks.astype(np.int64)).repeat_interleave(
        2, 0).repeat_interleave(2, 1))  # fmt: skip
    assert with_cache is False or len(cache) == 1


def test_bilinear_targets_equal_grid_sample_on_a_random_view():
    """Spatial interpolation of the float16 pyramid and DINO map = torch grid_sample (align_corners=False, border
    padding) of the same maps, at one cached scale; the mask target is the nearest cell's embedding."""
    view = make_view(seed=2, num_scales=1)
    gen = torch.Generator().manual_seed(3)
    uv = torch.rand(500, 2, generator=gen) * 1.2 - 0.1
    got = sample_view_targets(view, uv, torch.rand(500, generator=gen), mask_weight=0.0)
    grid = (uv * 2 - 1)[None, None]

    def reference(fmap):
        fmap = torch.from_numpy(fmap.astype(np.float32)).permute(2, 0, 1)[None]
        return F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=False)[0, :, 0].T

    tile = reference(view.pyramid[0])
    valid = tile.norm(dim=-1) > 0.5
    torch.testing.assert_close(got.clip_target[valid], F.normalize(tile[valid], dim=-1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got.dino_target, reference(view.dino), atol=1e-5, rtol=1e-5)
    clamped = uv.clamp(0, 1 - 1e-7)
    cells = view.masks[(clamped[:, 1] * 30).long().numpy(), (clamped[:, 0] * 40).long().numpy()]
    assert got.mask_ids.tolist() == cells.tolist() and (got.mask_ids >= 0).any() and (got.mask_ids < 0).any()


def test_tensor_cache_keeps_the_most_recent_views_within_its_budget():
    views = [make_view(seed=s) for s in range(4)]
    size = load_view_tensors(views[0]).nbytes
    cache = ViewTensorCache(max_bytes=2 * size + size // 2)
    for key in ("a", "b", "a", "c"):  # c drops b, the least recently used
        cache.get(key, views["abc".index(key)])
    assert list(cache._views) == ["a", "c"] and cache.nbytes == 2 * size
    tiny = ViewTensorCache(max_bytes=size - 1)  # a view over budget is read but never kept
    assert tiny.get("a", views[0]).nbytes == size and len(tiny) == 0


def test_corrupt_mask_ids_are_caught_when_the_view_is_read():
    view = make_view()
    view.masks[0, 0] = 6  # only 6 masks: ids 0..5
    with pytest.raises(CacheError, match="mask id 6 of view 'frame_0' outside -1..5"):
        load_view_tensors(view)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_sampling_from_pinned_memory_gives_the_closed_form():
    cache = ViewTensorCache(max_bytes=1 << 24, pin_memory=True)
    semantics = ViewSemantics(affine_view(), 16, 20, "cuda", 0.5, cache)
    uv, scale, _, _ = affine_pixels()
    got = semantics.sample(uv.cuda(), scale.cuda())
    mask_ids, clip_target, dino = expected_targets(uv.numpy(), scale.numpy(), 0.5)
    assert cache.get("affine", affine_view()).masks.is_pinned() and got.clip_target.is_cuda
    assert got.mask_ids.cpu().tolist() == mask_ids.tolist() and bool(got.clip_valid.all())
    np.testing.assert_allclose(got.clip_target.cpu().numpy(), clip_target, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got.dino_target.cpu().numpy(), dino, rtol=0, atol=1e-5)
