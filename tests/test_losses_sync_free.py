"""The sync-free semantic losses equal the implementations they replaced (commit b45cb6e), values and gradients.

The old functions are copied here verbatim as the reference: they indexed by boolean masks and used torch.unique,
which make the host wait for the GPU at every training step.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ilov3splat_ns.losses import instance_contrastive_loss, language_huber_loss


def reference_huber(pred, target, valid, delta=1.25):
    pred_valid = pred[valid]
    if pred_valid.shape[0] == 0:
        return pred.sum() * 0.0
    per_channel = F.huber_loss(pred_valid, target[valid].to(pred.dtype), reduction="none", delta=delta)
    return per_channel.sum(dim=-1).mean()


def reference_instance(instance_features, mask_ids, gamma=1.0, neg_weight=0.1, reduction="paper"):
    in_mask = mask_ids >= 0
    features = instance_features[in_mask]
    zero = instance_features.sum() * 0.0
    if features.shape[0] == 0:
        return zero, zero, zero
    present_ids, compact_ids, counts = torch.unique(mask_ids[in_mask], return_inverse=True, return_counts=True)
    num_masks = present_ids.shape[0]
    counts = counts.to(features.dtype)
    sums = torch.zeros(num_masks, features.shape[1], dtype=features.dtype).index_add(0, compact_ids, features)
    prototypes = sums / counts[:, None]
    sq_to_prototype = (features - prototypes[compact_ids]).pow(2).sum(dim=-1)
    per_mask_spread = torch.zeros(num_masks, dtype=features.dtype).index_add(0, compact_ids, sq_to_prototype) / counts
    sq_between = (prototypes[:, None, :] - prototypes[None, :, :]).pow(2).sum(dim=-1)
    off_diagonal = ~torch.eye(num_masks, dtype=torch.bool)
    hinge = F.relu(gamma - sq_between[off_diagonal])
    if reduction == "paper":
        positive = per_mask_spread.sum()
        negative = hinge.sum() if hinge.numel() > 0 else zero
    else:
        positive = per_mask_spread.mean()
        negative = hinge.mean() if hinge.numel() > 0 else zero
    return positive + neg_weight * negative, positive, negative


def _grads(fn, *inputs):
    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]
    out = fn(*leaves)
    out = out if isinstance(out, tuple) else (out,)
    out[0].backward()
    return [o.detach() for o in out], [leaf.grad for leaf in leaves]


@pytest.mark.parametrize("valid_fraction", [0.0, 0.3, 1.0])
def test_huber_equals_the_indexing_reference(valid_fraction):
    gen = torch.Generator().manual_seed(1)
    pred = 2 * torch.randn(300, 16, generator=gen, dtype=torch.float64)
    target = torch.randn(300, 16, generator=gen, dtype=torch.float64)
    valid = torch.rand(300, generator=gen) < valid_fraction
    target[~valid] = float("nan")  # must not leak from invalid pixels
    (new,), (new_grad,) = _grads(lambda p: language_huber_loss(p, target, valid), pred)
    (old,), (old_grad,) = _grads(lambda p: reference_huber(p, target, valid), pred)
    assert torch.isfinite(new) and torch.isfinite(new_grad).all()
    torch.testing.assert_close(new, old, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(new_grad, old_grad, rtol=1e-12, atol=1e-12)
    if valid_fraction == 0.0:
        assert new.item() == 0.0 and not new_grad.any()


@pytest.mark.parametrize("reduction", ["paper", "mean"])
@pytest.mark.parametrize(
    "case",
    ["many masks", "absent and non-contiguous ids", "one mask", "no mask pixels", "all pixels one id, K slots"],
)
def test_instance_loss_equals_the_unique_reference(reduction, case):
    gen = torch.Generator().manual_seed(2)
    num_pixels, num_masks = 500, 40
    features = torch.randn(num_pixels, 8, generator=gen, dtype=torch.float64) * 0.4
    ids = torch.randint(-1, num_masks, (num_pixels,), generator=gen)
    if case == "absent and non-contiguous ids":
        ids = torch.where(ids % 3 == 0, -1, ids * 2)  # ids 2, 4, 8, ...; a third of the ids absent
        num_masks = 2 * num_masks
    elif case == "one mask":
        ids = torch.where(ids >= 0, 7, -1)
    elif case == "no mask pixels":
        ids = torch.full_like(ids, -1)
    elif case == "all pixels one id, K slots":
        ids = torch.full_like(ids, 3)
    for k in (num_masks, None):  # the view's K, or inferred from the ids

        def new_fn(f):
            return tuple(instance_contrastive_loss(f, ids, gamma=1.0, neg_weight=0.3, reduction=reduction,
                                                   num_masks=k))  # fmt: skip

        new, new_grad = _grads(new_fn, features)
        old, old_grad = _grads(lambda f: reference_instance(f, ids, 1.0, 0.3, reduction), features)
        for a, b in zip(new, old):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(new_grad[0], old_grad[0], rtol=1e-12, atol=1e-12)
    if case in ("many masks", "absent and non-contiguous ids"):
        assert new[2].item() > 0  # the hinge is exercised


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("mode", [None, "default", "reduce-overhead"])
def test_the_semantic_part_of_a_step_never_waits_for_the_gpu(mode):
    """Pixel sampling, target sampling on the device, decoders, losses and their backward, eager, compiled and as
    CUDA graphs: no host-device sync once warm (torch.cuda.set_sync_debug_mode raises on any it sees)."""
    from joint_models import compiled_joint_model, view_semantics

    from ilov3splat_ns.ilov3splat_model import _sampled_semantic_terms, _semantic_terms
    from ilov3splat_ns.kernels.compiled import CompiledFunction
    from ilov3splat_ns.kernels.lattice import random_lattice

    model = compiled_joint_model("cuda", clip_dim=24)
    model._semantic_functions = (
        CompiledFunction(_semantic_terms, mode),
        CompiledFunction(_sampled_semantic_terms, mode),
    )
    semantics = view_semantics("cuda")
    lattice = random_lattice(33, 43, 2)
    features = torch.randn(lattice.lattice_height, lattice.lattice_width, model.semantic_heads.feature_dim,
                           device="cuda", requires_grad=True)  # fmt: skip
    for warm in (True, True, False):  # compiled / recorded in the first steps
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode(0 if warm else "error")
        try:
            losses = model._semantic_losses(features, semantics, lattice)
            sum(losses.values()).backward()
        finally:
            torch.cuda.set_sync_debug_mode(0)
    assert set(losses) == {"language_loss", "instance_loss", "dino_loss"}
    assert all(f.compiled == (mode is not None) for f in model._semantic_functions)
    assert torch.isfinite(features.grad).all() and features.grad.abs().sum() > 0
