"""Semantic targets sampled on the device from a view's tensors equal the numpy path on its memory-mapped files."""

from __future__ import annotations

import pytest
import torch
from joint_models import make_view

from ilov3splat_ns.data.datamanager import ViewSemantics
from ilov3splat_ns.data.targets import sample_view_targets
from ilov3splat_ns.data.view_tensors import ViewTensorCache, load_view_tensors, sample_view_tensors
from ilov3splat_ns.formats.cache import CacheError


def _pixels(num: int, seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    uv = torch.rand(num, 2, generator=gen)
    uv[:8] = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 1.0], [1.0, 0.0], [0.5, 0.0], [0.999, 0.5], [1e-4, 0.3],
                           [0.25, 1.0]])  # fmt: skip
    scale = torch.rand(num, generator=gen) * 0.8  # also outside the cached range 0.1-0.6
    return uv, scale


@pytest.mark.parametrize("mask_weight", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("with_scale", [True, False])
@pytest.mark.parametrize("layout", ["full", "no pyramid", "one scale", "masks and clip only"])
def test_device_sampling_equals_the_numpy_path(mask_weight, with_scale, layout):
    view = make_view(
        pyramid=layout in ("full", "one scale"), dino=layout != "masks and clip only",
        num_scales=1 if layout == "one scale" else 4,
    )  # fmt: skip
    uv, scale = _pixels(700)
    scale = scale if with_scale else None
    old = sample_view_targets(view, uv, scale, mask_weight)
    new = sample_view_tensors(load_view_tensors(view), uv, scale, mask_weight)
    assert torch.equal(new.mask_ids, old.mask_ids) and torch.equal(new.clip_valid, old.clip_valid)
    assert 0 < int(old.clip_valid.sum()) < 700 or layout in ("full", "one scale")
    torch.testing.assert_close(new.clip_target, old.clip_target, rtol=0, atol=2e-6)
    if old.dino_target is None:
        assert new.dino_target is None
    else:
        torch.testing.assert_close(new.dino_target, old.dino_target, rtol=0, atol=2e-6)


def test_view_semantics_samples_the_same_with_and_without_the_tensor_cache():
    view = make_view(seed=3)
    uv, scale = _pixels(256, seed=4)
    cache = ViewTensorCache(max_bytes=1 << 20)
    with_cache = ViewSemantics(view, 60, 80, tensor_cache=cache).sample(uv, scale)
    without = ViewSemantics(view, 60, 80).sample(uv, scale)
    for a, b in zip(with_cache, without):
        torch.testing.assert_close(a, b, rtol=0, atol=2e-6)
    assert len(cache) == 1 and cache.nbytes == load_view_tensors(view).nbytes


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
def test_cuda_sampling_from_pinned_memory_equals_the_numpy_path():
    view = make_view(seed=5)
    uv, scale = _pixels(4096, seed=6)
    cache = ViewTensorCache(max_bytes=1 << 24, pin_memory=True)
    semantics = ViewSemantics(view, 60, 80, "cuda", 0.5, cache)
    new = semantics.sample(uv.cuda(), scale.cuda())
    old = sample_view_targets(view, uv, scale, 0.5)
    assert cache.get("frame_0", view).masks.is_pinned() and new.clip_target.is_cuda
    assert torch.equal(new.mask_ids.cpu(), old.mask_ids) and torch.equal(new.clip_valid.cpu(), old.clip_valid)
    torch.testing.assert_close(new.clip_target.cpu(), old.clip_target, rtol=0, atol=2e-6)
    torch.testing.assert_close(new.dino_target.cpu(), old.dino_target, rtol=0, atol=2e-6)
