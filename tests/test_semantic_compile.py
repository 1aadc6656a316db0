"""The compiled semantic losses (torch.compile of target sampling, decoders and losses) equal the eager ones in
values and gradients. On the CPU the graphs are traced and partitioned as on a GPU but run by the "aot_eager"
backend (no code generation); the GPU group runs Inductor's generated kernels."""

from __future__ import annotations

import warnings

import pytest
import torch
from joint_models import CountingFunction, FixedTargets, compiled_joint_model, view_semantics
from nerfstudio.cameras.cameras import Cameras, CameraType

from ilov3splat_ns.ilov3splat_model import (
    _sampled_semantic_terms,
    _semantic_terms,
    compile_bucket,
)
from ilov3splat_ns.kernels.compiled import CompiledFunction

CUDA_MARKS = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def camera(width: int = 43, height: int = 33) -> Cameras:
    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0]])[None]
    return Cameras(camera_to_worlds=c2w, fx=42.0, fy=42.0, cx=width / 2, cy=height / 2, width=width, height=height,
                   camera_type=CameraType.PERSPECTIVE)  # fmt: skip


def step(model, semantics, steps: int = 2):
    """Losses and gradients of the last of `steps` steps (the compiled function runs compiled from the first)."""
    for i in range(steps):
        torch.manual_seed(4 + i)
        outputs = model.get_outputs(camera().to(model.device))
        losses = model._semantic_losses(outputs["semantic_features"], semantics, outputs.get("semantic_lattice"))
        params = {name: p for name, p in model.named_parameters() if p.requires_grad}
        grads = torch.autograd.grad(sum(losses.values()), list(params.values()), allow_unused=True)
    return {k: v.detach() for k, v in losses.items()}, dict(zip(params, grads))


def _assert_same(got, expected, rtol, atol):
    (got_losses, got_grads), (losses, grads) = got, expected
    assert set(got_losses) == set(losses) == {"language_loss", "instance_loss", "dino_loss"}
    for name, value in losses.items():
        torch.testing.assert_close(got_losses[name], value, rtol=rtol, atol=atol, msg=name)
        assert value > 0
    for name, grad in grads.items():
        if grad is None:
            assert got_grads[name] is None, name
            continue
        torch.testing.assert_close(got_grads[name], grad, rtol=rtol, atol=atol + 1e-5 * float(grad.abs().max()),
                                   msg=name)  # fmt: skip


@pytest.mark.parametrize("device,backend", [("cpu", "aot_eager"), pytest.param("cuda", "inductor", marks=CUDA_MARKS)])
@pytest.mark.parametrize("targets", ["sampled on the device", "given"])
def test_compiled_semantic_losses_equal_eager(device, backend, targets):
    sampled = targets == "sampled on the device"
    semantics = view_semantics(device) if sampled else FixedTargets(device=device)
    clip_dim = 24 if sampled else 12
    eager = step(compiled_joint_model(device, clip_dim=clip_dim), semantics)
    compiled_model = compiled_joint_model(device, compile_backend=backend, clip_dim=clip_dim)
    compiled = step(compiled_model, semantics)
    functions = compiled_model._semantic_functions
    assert all(f.compiled for f in functions)  # no fallback happened
    assert [f.calls for f in functions] == ([0, 2] if sampled else [2, 0])
    rtol, atol = (1e-5, 1e-6) if device == "cpu" else (1e-4, 1e-5)
    _assert_same(compiled, eager, rtol, atol)


def test_mask_slot_buckets_leave_the_instance_loss_unchanged():
    from ilov3splat_ns.losses import instance_contrastive_loss

    assert [compile_bucket(k) for k in (0, 1, 16, 17, 33, 64, 65, 200)] == [16, 16, 16, 32, 64, 64, 128, 256]
    g = torch.Generator().manual_seed(0)
    features = torch.randn(500, 8, generator=g, dtype=torch.float64, requires_grad=True)
    ids = torch.randint(-1, 11, (500,), generator=g)
    ids[ids == 4] = 7  # a mask id without pixels
    for reduction in ("mean", "paper"):
        exact = instance_contrastive_loss(features, ids, neg_weight=0.5, reduction=reduction, num_masks=11).total
        padded = instance_contrastive_loss(features, ids, neg_weight=0.5, reduction=reduction, num_masks=16).total
        torch.testing.assert_close(padded, exact, rtol=1e-12, atol=1e-12)
        grads = [torch.autograd.grad(t, features)[0] for t in (exact, padded)]
        torch.testing.assert_close(grads[1], grads[0], rtol=1e-12, atol=1e-12)


def test_a_failing_compiler_falls_back_to_eager_with_one_warning():
    def broken_backend(graph, example_inputs):
        raise RuntimeError("no compiler here")

    calls = []

    def fn(x):
        calls.append(1)
        return (x * 2).sum()

    compiled = CompiledFunction(fn, "default", backend=broken_backend, name="the test function")
    x = torch.arange(4.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert compiled(x) == 12.0
        assert compiled(x) == 12.0
    assert not compiled.compiled
    assert sum("the test function" in str(w.message) for w in caught) == 1
    with pytest.raises(ValueError):
        CompiledFunction(fn, "fastest")


def test_cuda_graph_mode_returns_clones_that_carry_gradients():
    """With "reduce-overhead" (CUDA graphs, whose outputs the next replay overwrites) the outputs are copies: an
    output that is an input of the graph comes back as a new tensor, equal in value, with the gradient unchanged."""

    def fn(x, y):
        return x, (x * y).sum(), None

    compiled = CompiledFunction(fn, "reduce-overhead", backend="aot_eager")
    x = torch.arange(4.0, requires_grad=True)
    y = torch.full((4,), 3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # aot_eager ignores the mode (a warning): only the wrapper is tested here
        same, total, none = compiled(x, y)
    assert compiled.compiled and none is None
    assert same.data_ptr() != x.data_ptr()
    torch.testing.assert_close(same, x.detach())
    (same.sum() + total).backward()
    torch.testing.assert_close(x.grad, torch.full((4,), 4.0))  # 1 from the clone, 3 from the product


def test_cuda_graph_mode_copies_the_gradients_a_replay_left_before_the_next():
    """Before each call in "reduce-overhead" mode the gradients on the module arguments' parameters are replaced by
    copies (a replay's backward outputs, which the next replay overwrites): new tensors, same values, so that
    accumulating over calls sums every call's gradient."""
    layer = torch.nn.Linear(3, 1)
    compiled = CompiledFunction(lambda module, x: module(x).sum(), "reduce-overhead", backend="aot_eager")
    x = torch.arange(6.0).reshape(2, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # aot_eager ignores the mode (a warning): only the wrapper is tested here
        compiled(layer, x).backward()
        first = layer.weight.grad
        compiled(layer, x).backward()
    assert compiled.compiled and layer.weight.grad.data_ptr() != first.data_ptr()
    torch.testing.assert_close(layer.weight.grad, 2 * x.sum(0, keepdim=True))
    torch.testing.assert_close(layer.bias.grad, torch.tensor([4.0]))


def eager_and_graphed_models():
    """(view semantics, an eager joint model, the same model with its semantic losses as CUDA graphs), on CUDA."""
    eager = compiled_joint_model("cuda", clip_dim=24)
    graphed = compiled_joint_model("cuda", clip_dim=24)
    graphed._semantic_functions = (
        CountingFunction(_semantic_terms, "reduce-overhead"),
        CountingFunction(_sampled_semantic_terms, "reduce-overhead"),
    )
    return view_semantics("cuda"), eager, graphed


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_graph_semantic_losses_equal_eager_and_outlive_the_next_step():
    """The semantic losses replayed as CUDA graphs (Inductor, "reduce-overhead") equal eager at every step, and the
    losses kept from one step (as nerfstudio keeps them for logging) still hold their values after the next."""
    semantics, eager, graphed = eager_and_graphed_models()
    kept = []
    for steps in (1, 2, 3, 4):  # recorded in the first steps, replayed after
        expected = step(eager, semantics, steps)
        got = step(graphed, semantics, steps)
        _assert_same(got, expected, 1e-4, 1e-5)
        kept.append((got[0], {k: v.clone() for k, v in got[0].items()}))
    assert all(f.compiled for f in graphed._semantic_functions)
    for losses, values in kept:
        for name, value in values.items():
            assert torch.equal(losses[name], value), name


def accumulated_gradients(model, semantics, steps: int) -> dict:
    """The parameters' gradients after `steps` backward passes with no zero_grad between them (accumulated)."""
    for i in range(steps):
        torch.manual_seed(4 + i)
        outputs = model.get_outputs(camera().to(model.device))
        losses = model._semantic_losses(outputs["semantic_features"], semantics, outputs.get("semantic_lattice"))
        sum(losses.values()).backward()
    return {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_graph_gradients_accumulate_over_steps_like_eager():
    """Gradients accumulated over steps without zero_grad (nerfstudio's gradient accumulation) through the CUDA-graph
    losses equal eager's: the backward graph's outputs, installed as `.grad`, are copied before the next replay
    overwrites them (pytorch/pytorch#169545: accessing them raised, or the sum silently lost steps)."""
    semantics, eager, graphed = eager_and_graphed_models()
    expected = accumulated_gradients(eager, semantics, 4)
    got = accumulated_gradients(graphed, semantics, 4)
    assert all(f.compiled for f in graphed._semantic_functions) and graphed._semantic_functions[1].calls == 4
    heads = {name for name, _ in graphed.named_parameters() if name.startswith("semantic_heads.")}
    assert heads and heads <= set(got) and set(got) == set(expected)
    for name, grad in expected.items():
        torch.testing.assert_close(got[name], grad, rtol=1e-4, atol=1e-5 + 1e-5 * float(grad.abs().max()), msg=name)
