"""The Triton hash-grid kernels against the per-level torch reference (itself held to a brute force in
tests/test_hash_grid.py): values, table gradients and position gradients.

On the CPU the kernels run in Triton's interpreter (``hash_grid_triton`` hands CPU tensors to
``InterpretedFunction``, so no TRITON_INTERPRET variable and no GPU are needed); the module skips with the reason
when the interpreter cannot run here. The ``gpu`` tests compile the same kernels on CUDA.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ilov3splat_ns.fields.encoding import MultiGridConfig, MultiGridEncoding
from ilov3splat_ns.kernels import hash_grid, hash_grid_triton
from ilov3splat_ns.kernels.hash_grid import (
    HashGridConfig,
    HashGridEncoding,
    grid_levels,
    hash_grid_reference,
    tcnn_available,
    tcnn_n_params,
)
from ilov3splat_ns.kernels.hash_grid_triton import hash_grid_triton as triton_encode

# Levels: dense R 5 / 8 (corner wrap at x = 1) / 12, then hashed (R 17 into 4096 entries).
CFG_DENSE_AND_HASHED = {
    "num_levels": 4,
    "features_per_level": 4,
    "log2_hashmap_size": 12,
    "base_resolution": 5,
    "per_level_scale": 1.5,
}
# Level 0 dense, levels 1-3 hashed into 1024 entries, F = 2.
CFG_MOSTLY_HASHED = {
    "num_levels": 4,
    "features_per_level": 2,
    "log2_hashmap_size": 10,
    "base_resolution": 4,
    "max_resolution": 64,
}
# All hashed into 256 entries, F = 1: many points share entries, so the atomic accumulation is exercised.
CFG_ALL_HASHED = {
    "num_levels": 2,
    "features_per_level": 1,
    "log2_hashmap_size": 8,
    "base_resolution": 16,
    "max_resolution": 40,
}
# F = 8 (the widest tcnn width), one dense and two hashed levels.
CFG_WIDE = {
    "num_levels": 3,
    "features_per_level": 8,
    "log2_hashmap_size": 9,
    "base_resolution": 6,
    "max_resolution": 24,
}
CONFIGS = [CFG_DENSE_AND_HASHED, CFG_MOSTLY_HASHED, CFG_ALL_HASHED, CFG_WIDE]


def _interpreter_problem() -> str | None:
    """None when a tiny encoding runs through Triton's interpreter here, else why not."""
    if hash_grid_triton.triton_import_error() is not None:
        return f"triton does not import: {hash_grid_triton.triton_import_error()}"
    try:
        cfg = HashGridConfig(num_levels=1, features_per_level=1, log2_hashmap_size=4, base_resolution=2)
        triton_encode(torch.zeros(1, 3), torch.zeros(tcnn_n_params(cfg)), grid_levels(cfg), 1)
    except Exception as error:  # noqa: BLE001 - any failure means "cannot test here", reported as the reason
        return f"Triton's interpreter fails here: {type(error).__name__}: {error}"
    return None


_PROBLEM = _interpreter_problem()
if _PROBLEM is not None:
    print(f"tests/test_hash_grid_triton.py: skipping the interpreter tests: {_PROBLEM}")
needs_interpreter = pytest.mark.skipif(_PROBLEM is not None, reason=_PROBLEM or "")


def random_tables(cfg, seed=0, device="cpu"):
    """Levels and O(1) random tables, so that a wrong corner or weight cannot hide below the tolerance."""
    config = HashGridConfig(**cfg)
    generator = torch.Generator().manual_seed(seed)
    params = torch.rand(tcnn_n_params(config), generator=generator) * 2 - 1
    return config, grid_levels(config), params.to(device)


def sample_points(n, seed, device="cpu"):
    """Random points in [-0.2, 1.2]^3 (some outside the box: wrapped vertices), cube corners and faces, a few
    far outside (negative vertices wrap through uint32)."""
    generator = torch.Generator().manual_seed(seed)
    inside = torch.rand(n, 3, generator=generator) * 1.4 - 0.2
    corners = torch.tensor([[a, b, c] for a in (0.0, 1.0) for b in (0.0, 1.0) for c in (0.0, 1.0)])
    special = torch.tensor([[0.5, 0.5, 0.0], [1.0, 0.3, 0.7], [0.9999999, 0.999, 0.25], [-3.1, 5.2, 0.4]])
    return torch.cat([inside, corners, special]).to(device)


def encode_with_grads(fn, x, params, levels, f, grad_out, need=(True, True)):
    """(out, dL/dx, dL/dparams) of ``sum(fn(x, params) * grad_out)``; a gradient not asked for is None."""
    x = x.clone().requires_grad_(need[0])
    params = params.clone().requires_grad_(need[1])
    out = fn(x, params, levels, f)
    wanted = [t for t, w in zip((x, params), need) if w]
    grads = iter(torch.autograd.grad(out, wanted, grad_out))
    return out.detach(), *(next(grads) if w else None for w in need)


def assert_equal_to_reference(cfg, x, grad_out, need=(True, True), device="cpu"):
    config, levels, params = random_tables(cfg, device=device)
    f = config.features_per_level
    got = encode_with_grads(triton_encode, x, params, levels, f, grad_out, need)
    expected = encode_with_grads(hash_grid_reference, x, params, levels, f, grad_out, need)
    # Values: the same float32 positions, rows and weights; only the order of the 8-corner sum may differ.
    torch.testing.assert_close(got[0], expected[0], rtol=0, atol=1e-6)
    if need[0]:
        # dL/dx = sum_l s_l * (...): terms of size ~s_l summed over levels in another order (and with FMAs on
        # CUDA), so the absolute error grows with the scales (1.2e-4 seen on an H200 for the authors' grids)
        atol = max(1e-4, 1e-6 * sum(level.scale for level in levels))
        torch.testing.assert_close(got[1], expected[1], rtol=1e-5, atol=atol)
        assert got[1].abs().max() > 1.0  # O(1) tables: the position gradient is not trivially zero
    if need[1]:
        # both sides accumulate with atomics on CUDA (up to ~1000 contributions an entry in the small tables)
        torch.testing.assert_close(got[2], expected[2], rtol=1e-5, atol=1e-5 if device == "cpu" else 5e-4)
        assert got[2].count_nonzero() > 0
    return got, expected


@needs_interpreter
@pytest.mark.parametrize("cfg", CONFIGS)
def test_triton_equals_reference_values_and_both_gradients(cfg):
    x = sample_points(200, seed=1)
    grad_out = torch.randn(x.shape[0], cfg["num_levels"] * cfg["features_per_level"],
                           generator=torch.Generator().manual_seed(2))  # fmt: skip
    assert_equal_to_reference(cfg, x, grad_out)


@needs_interpreter
@pytest.mark.parametrize("need", [(True, False), (False, True)])
def test_triton_one_gradient_at_a_time(need):
    # The kernel skips the atomics it is not asked for; the other gradient must be unchanged.
    x = sample_points(64, seed=3)
    grad_out = torch.randn(x.shape[0], 16, generator=torch.Generator().manual_seed(4))
    assert_equal_to_reference(CFG_DENSE_AND_HASHED, x, grad_out, need=need)


@needs_interpreter
def test_triton_collisions_accumulate_every_contribution():
    # 2000 points into a 256-entry table at F = 1: each entry receives ~60 contributions per level; the table
    # gradient must be their full sum (a lost atomic update would show here), and sum(grad) = sum_n,l g * 1.
    cfg = CFG_ALL_HASHED
    config, levels, params = random_tables(cfg)
    x = torch.rand(2000, 3, generator=torch.Generator().manual_seed(5))
    grad_out = torch.ones(2000, config.out_dim)
    _, _, grad_params = encode_with_grads(triton_encode, x, params, levels, 1, grad_out, (False, True))
    # trilinear weights sum to 1, so every point gives exactly 1 per level
    torch.testing.assert_close(grad_params.sum(), torch.tensor(2000.0 * cfg["num_levels"]), rtol=1e-5, atol=0)
    _, _, expected = encode_with_grads(hash_grid_reference, x, params, levels, 1, grad_out, (False, True))
    torch.testing.assert_close(grad_params, expected, rtol=1e-5, atol=1e-4)


@needs_interpreter
def test_triton_through_the_module_and_empty_input():
    # HashGridEncoding(implementation="triton") takes the Triton path on CPU tensors (the interpreter) and equals
    # the reference module with the same parameters; the multi-grid concatenation is unchanged.
    grids = (HashGridConfig(**CFG_MOSTLY_HASHED), HashGridConfig(**CFG_DENSE_AND_HASHED))
    encodings = {}
    for impl in ("triton", "reference"):
        config = MultiGridConfig(grids=tuple(dataclasses.replace(g, implementation=impl) for g in grids))
        torch.manual_seed(0)
        encodings[impl] = MultiGridEncoding(config)
        with torch.no_grad():
            for grid in encodings[impl].grids:
                grid.params.uniform_(-1, 1)
    calls = []
    original = hash_grid_triton.hash_grid_triton

    def spy(*args, **kwargs):
        calls.append(args[0].shape[0])
        return original(*args, **kwargs)

    x = torch.rand(5, 7, 3, generator=torch.Generator().manual_seed(6))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(hash_grid_triton, "hash_grid_triton", spy)
        got = encodings["triton"](x)
        empty = encodings["triton"](torch.zeros(0, 3))
    assert calls == [35, 35, 0, 0]
    torch.testing.assert_close(got, encodings["reference"](x), rtol=0, atol=1e-6)
    assert got.shape == (5, 7, 8 + 16) and empty.shape == (0, 24)


def test_auto_on_cpu_keeps_the_reference():
    # The interpreter is for tests only: "auto" never sends CPU tensors to Triton.
    enc = HashGridEncoding(HashGridConfig(**CFG_DENSE_AND_HASHED))
    assert not enc._uses_triton(torch.zeros(1, 3))


# --------------------------------------------------------------------------------------------------------------
# The compiler's front end (no GPU needed: Triton generates sm_90 code on any machine)
# --------------------------------------------------------------------------------------------------------------

_ARG_TYPES = {"scale_ptr": "*fp64", "res_ptr": "*i32", "size_ptr": "*i32", "offset_ptr": "*i64", "dense_ptr": "*i32",
              "n_points": "i32", "out_stride": "i32"}  # fmt: skip
"""Triton types of the kernels' non-float32 arguments (the rest are float32 pointers)."""


def _compile_for_sm90(kernel, constants):
    """`kernel` compiled for sm_90 as `JITFunction.run` calls it: which parameters are constexpr comes from the
    function's own annotations, as on a GPU."""
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    constexprs = {p.name: constants[p.name] for p in kernel.params if p.is_constexpr}
    signature = {p.name: "constexpr" if p.is_constexpr else _ARG_TYPES.get(p.name, "*fp32") for p in kernel.params}
    return triton.compile(ASTSource(fn=kernel, signature=signature, constexprs=constexprs),
                          target=GPUTarget("cuda", 90, 32))  # fmt: skip


triton = pytest.importorskip("triton") if hash_grid_triton.triton_import_error() is None else None
needs_front_end = pytest.mark.skipif(triton is None, reason=f"triton: {hash_grid_triton.triton_import_error()}")


@needs_front_end
def test_compiled_kernels_build_for_sm90_with_their_constexprs():
    """The kernels the CUDA path launches, compiled for an H100 as the JIT would: F, BLOCK, NEED_* are constexpr
    (lost with the annotations, BLOCK became a runtime integer and every CUDA compile failed in tl.arange, which
    the interpreter never noticed)."""
    forward, backward = hash_grid_triton._kernels(interpret=False)
    assert [p.name for p in forward.params if p.is_constexpr] == ["F", "BLOCK"]
    assert [p.name for p in backward.params if p.is_constexpr] == ["F", "BLOCK", "NEED_PARAMS", "NEED_X"]
    constants = {"F": 4, "BLOCK": hash_grid_triton.CUDA_BLOCK, "NEED_PARAMS": True, "NEED_X": True}
    for kernel in (forward, backward):
        assert f".entry {kernel.fn.__name__}" in _compile_for_sm90(kernel, constants).asm["ptx"]


@needs_front_end
def test_a_failed_compile_is_summarised_by_its_innermost_error():
    """Triton re-raises an error inside a device function at the call site without its message; the one-line
    summary (the auto fallback's warning) names the innermost error, its position and source line."""
    with pytest.raises(Exception) as caught:
        _compile_for_sm90(_kernel_with_a_bad_helper, {})
    summary = hash_grid_triton.error_summary(caught.value)
    assert summary.startswith("CompilationError: ValueError: arange's range must be a power of 2 (at ")
    assert summary.endswith("in `return tl.load(x_ptr + tl.arange(0, 3))`)")
    assert hash_grid_triton.error_summary(RuntimeError("no GPU")) == "RuntimeError: no GPU"


if triton is not None:
    import triton.language as tl

    @triton.jit
    def _bad_helper(x_ptr):
        return tl.load(x_ptr + tl.arange(0, 3))

    @triton.jit
    def _kernel_with_a_bad_helper(x_ptr):
        tl.store(x_ptr, _bad_helper(x_ptr))


# --------------------------------------------------------------------------------------------------------------
# CUDA (compiled kernels)
# --------------------------------------------------------------------------------------------------------------

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("cfg", CONFIGS)
def test_triton_equals_reference_on_cuda(cfg):
    x = sample_points(20_000, seed=7, device="cuda")
    grad_out = torch.randn(x.shape[0], cfg["num_levels"] * cfg["features_per_level"], device="cuda")
    assert_equal_to_reference(cfg, x, grad_out, device="cuda")


@pytest.mark.gpu
@needs_cuda
def test_triton_equals_reference_on_cuda_authors_grids():
    # The authors' two grids (24 levels, 2^19 entries, 35M parameters), 100k points.
    for grid in MultiGridConfig().grids:
        cfg = {k: getattr(grid, k) for k in ("num_levels", "features_per_level", "log2_hashmap_size",
                                             "base_resolution", "max_resolution")}  # fmt: skip
        x = sample_points(100_000, seed=8, device="cuda")
        grad_out = torch.randn(x.shape[0], grid.out_dim, device="cuda")
        assert_equal_to_reference(cfg, x, grad_out, device="cuda")


@pytest.mark.gpu
@needs_cuda
def test_auto_on_cuda_uses_triton_without_tcnn():
    if tcnn_available():
        pytest.skip("tinycudann is installed: auto picks it")
    enc = HashGridEncoding(HashGridConfig(**CFG_DENSE_AND_HASHED)).cuda()
    assert enc._uses_triton(torch.zeros(1, 3, device="cuda"))
    enc(torch.rand(100, 3, device="cuda")).sum().backward()
    assert hash_grid._TRITON_RUNTIME_ERROR is None
