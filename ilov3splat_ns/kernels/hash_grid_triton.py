"""Multi-resolution hash-grid encoding as Triton kernels (no compilation step for the user: Triton ships with
CUDA builds of PyTorch and compiles the kernels on first use).

Same layout, hashing and arithmetic as :func:`ilov3splat_ns.kernels.hash_grid.hash_grid_reference` (tcnn's
conventions, see that module's docstring and docs/hash_grid.md):

- ``p = fmaf(s_l, x, 0.5)`` is evaluated as ``float32(float64(x) * s_l + 0.5)``, exactly as the reference does
  (the float32 product is exact in float64, so this is the single-rounding FMA); the per-axis weights
  ``(1 - t, t)`` and their product ``(w_x * w_y) * w_z`` are the reference's float32 operations;
- vertex indices are uint32 (points outside [0, 1] wrap like tcnn's unsigned arithmetic), dense
  ``i + j R + k R^2`` or the coherent prime hash, ``mod T_l``.

Only the sum over the 8 corners may differ from the reference in the last bits (summation order, FMA).

One program handles ``BLOCK`` points of one level (grid ``[ceil(N / BLOCK), L]``, levels outermost, so the
points of one level run together and share that level's table in L2). The forward stores only the output;
the backward recomputes positions, rows and weights from ``x`` (nothing of size [N, L, 8] is saved) and
accumulates table gradients with float32 atomics, and position gradients ``dL/dx = s_l * dL/dt`` with atomics
over the levels.

CUDA tensors run the compiled kernels; CPU tensors run the same kernels through Triton's interpreter (exact but
slow: meant for tests, ``tests/test_hash_grid_triton.py``).
"""

import types
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

try:
    import triton
    import triton.language as tl
    from triton.compiler.errors import CompilationError

    _TRITON_IMPORT_ERROR: str | None = None
    TRITON_ERRORS: tuple[type[BaseException], ...] = (CompilationError, RuntimeError, ImportError, OSError)
    """What a failed compile or launch raises (a GPU or driver Triton cannot target)."""
except (ImportError, OSError, RuntimeError) as error:  # not installed, or a broken install
    triton, tl = None, None
    _TRITON_IMPORT_ERROR = f"{type(error).__name__}: {error}"
    TRITON_ERRORS = (RuntimeError,)

TRITON_FEATURES_PER_LEVEL = (1, 2, 4, 8)
"""Feature counts per level the kernels handle (tl.arange needs a power of two; tcnn's set)."""
CUDA_BLOCK = 128
"""Points per program on CUDA."""
INTERPRETER_BLOCK = 1024
"""Points per program in the interpreter (it runs programs one after another in Python: fewer, larger ones)."""


def triton_import_error() -> str | None:
    """Why ``import triton`` failed, or None."""
    return _TRITON_IMPORT_ERROR


def triton_available(device: torch.device | None = None) -> bool:
    """True when the Triton kernels can run on ``device`` (CUDA: compiled; CPU: the interpreter)."""
    if triton is None:
        return False
    if device is None or torch.device(device).type == "cuda":
        return torch.cuda.is_available()
    return torch.device(device).type == "cpu"


def error_summary(error: BaseException) -> str:
    """One line for a failed compile or launch. Triton re-raises a failure inside a device function at each call
    site with no message, the real one kept only as the cause: this names the innermost error, and the position and
    source line of the innermost compile error."""
    chain = [error]
    while chain[-1].__cause__ is not None:
        chain.append(chain[-1].__cause__)
    inner = chain[-1]
    message = next((line.strip() for line in reversed(str(inner).splitlines()) if line.strip() not in ("", "^")), "")
    summary = f"{type(error).__name__}: " + ("" if inner is error else f"{type(inner).__name__}: ") + message
    for link in reversed(chain):
        lines = [line.strip() for line in str(link).splitlines()]
        if lines and lines[0].startswith("at ") and "^" in lines[2:]:
            summary += f" ({lines[0].rstrip(':')} in `{lines[lines.index('^', 2) - 1]}`)"
            break
    return summary


if triton is not None:

    def _program_level(scale_ptr, res_ptr, size_ptr, offset_ptr, dense_ptr, n_points, BLOCK: tl.constexpr):
        """This program's level and points (grid ``[ceil(N / BLOCK), L]``): the point indices [BLOCK] and their
        in-range mask, the level's grid scale s (float64), resolution R and table size T (uint32), first row
        (int64) and dense flag."""
        level = tl.program_id(1)
        idx = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        res = tl.load(res_ptr + level).to(tl.uint32, bitcast=True)
        size = tl.load(size_ptr + level).to(tl.uint32, bitcast=True)
        offset, dense = tl.load(offset_ptr + level), tl.load(dense_ptr + level) != 0
        return level, idx, idx < n_points, tl.load(scale_ptr + level), res, size, offset, dense

    def _level_cells(x_ptr, idx, mask, scale):
        """Cell of each point at one level: its low vertex (uint32, wrapping outside [0, 1] like tcnn) and the
        position inside the cell (t in [0, 1)) per axis, from ``p = fmaf(s, x, 0.5)`` rounded once."""
        px = (tl.load(x_ptr + idx * 3, mask=mask, other=0.0).to(tl.float64) * scale + 0.5).to(tl.float32)
        py = (tl.load(x_ptr + idx * 3 + 1, mask=mask, other=0.0).to(tl.float64) * scale + 0.5).to(tl.float32)
        pz = (tl.load(x_ptr + idx * 3 + 2, mask=mask, other=0.0).to(tl.float64) * scale + 0.5).to(tl.float32)
        vx, vy, vz = tl.floor(px), tl.floor(py), tl.floor(pz)
        # (uint32)(int)floor(p)
        lx = vx.to(tl.int32).to(tl.uint32, bitcast=True)
        ly = vy.to(tl.int32).to(tl.uint32, bitcast=True)
        lz = vz.to(tl.int32).to(tl.uint32, bitcast=True)
        return lx, ly, lz, px - vx, py - vy, pz - vz

    def _corner(lx, ly, lz, tx, ty, tz, res, size, offset, dense, F: tl.constexpr, DX: tl.constexpr,
                DY: tl.constexpr, DZ: tl.constexpr):  # fmt: skip
        """Offset [BLOCK] into ``params`` of the first feature of corner (DX, DY, DZ) of each point's cell, and its
        per-axis weights [BLOCK]: row dense ``i + j R + k R^2`` or tcnn's CoherentPrime hash (primes 1, 2654435761,
        805459861) in uint32, ``mod T``, after the level's ``offset``."""
        if DX == 1:
            ix, wx = lx + 1, tx
        else:
            ix, wx = lx, 1.0 - tx
        if DY == 1:
            iy, wy = ly + 1, ty
        else:
            iy, wy = ly, 1.0 - ty
        if DZ == 1:
            iz, wz = lz + 1, tz
        else:
            iz, wz = lz, 1.0 - tz
        hashed = ix ^ (iy * 2654435761) ^ (iz * 805459861)
        row = tl.where(dense, ix + iy * res + iz * (res * res), hashed) % size
        return (row.to(tl.int64) + offset) * F, wx, wy, wz

    def _hash_grid_fwd(
        x_ptr,  # [N, 3] float32
        params_ptr,  # [n_params] float32
        out_ptr,  # [N, L * F] float32
        scale_ptr,  # [L] float64
        res_ptr,  # [L] int32 (resolution R, dense stride)
        size_ptr,  # [L] int32 (table size T)
        offset_ptr,  # [L] int64 (first row of the level)
        dense_ptr,  # [L] int32 (1: dense indexing)
        n_points,
        out_stride,  # L * F
        F: tl.constexpr,
        BLOCK: tl.constexpr,
    ):
        level, idx, mask, scale, res, size, offset, dense = _program_level(
            scale_ptr, res_ptr, size_ptr, offset_ptr, dense_ptr, n_points, BLOCK
        )
        feat = tl.arange(0, F)
        lx, ly, lz, tx, ty, tz = _level_cells(x_ptr, idx, mask, scale)
        acc = tl.full([BLOCK, F], 0.0, tl.float32)
        for dz in tl.static_range(2):
            for dy in tl.static_range(2):
                for dx in tl.static_range(2):
                    base, wx, wy, wz = _corner(lx, ly, lz, tx, ty, tz, res, size, offset, dense, F, dx, dy, dz)
                    values = tl.load(params_ptr + base[:, None] + feat[None, :], mask=mask[:, None], other=0.0)
                    acc += ((wx * wy) * wz)[:, None] * values
        tl.store(out_ptr + idx[:, None] * out_stride + level * F + feat[None, :], acc, mask=mask[:, None])

    def _hash_grid_bwd(
        x_ptr,  # [N, 3] float32
        params_ptr,  # [n_params] float32
        grad_out_ptr,  # [N, L * F] float32
        grad_params_ptr,  # [n_params] float32, accumulated into
        grad_x_ptr,  # [N, 3] float32, accumulated into
        scale_ptr,
        res_ptr,
        size_ptr,
        offset_ptr,
        dense_ptr,
        n_points,
        out_stride,
        F: tl.constexpr,
        BLOCK: tl.constexpr,
        NEED_PARAMS: tl.constexpr,
        NEED_X: tl.constexpr,
    ):
        level, idx, mask, scale, res, size, offset, dense = _program_level(
            scale_ptr, res_ptr, size_ptr, offset_ptr, dense_ptr, n_points, BLOCK
        )
        feat = tl.arange(0, F)
        g = tl.load(grad_out_ptr + idx[:, None] * out_stride + level * F + feat[None, :], mask=mask[:, None], other=0.0)
        # the forward's cells, rows and weights, recomputed instead of saved
        lx, ly, lz, tx, ty, tz = _level_cells(x_ptr, idx, mask, scale)
        gtx = tl.full([BLOCK], 0.0, tl.float32)
        gty = tl.full([BLOCK], 0.0, tl.float32)
        gtz = tl.full([BLOCK], 0.0, tl.float32)
        for dz in tl.static_range(2):
            for dy in tl.static_range(2):
                for dx in tl.static_range(2):
                    base, wx, wy, wz = _corner(lx, ly, lz, tx, ty, tz, res, size, offset, dense, F, dx, dy, dz)
                    offs = base[:, None] + feat[None, :]
                    if NEED_PARAMS:
                        contrib = ((wx * wy) * wz)[:, None] * g
                        tl.atomic_add(grad_params_ptr + offs, contrib, mask=mask[:, None], sem="relaxed")
                    if NEED_X:
                        # d w_c / d t_d = ±(product of the other two axes' weights)
                        values = tl.load(params_ptr + offs, mask=mask[:, None], other=0.0)
                        dot = tl.reduce(values * g, 1, tl.standard._sum_combine)
                        if dx == 1:
                            gtx += wz * wy * dot
                        else:
                            gtx -= wz * wy * dot
                        if dy == 1:
                            gty += wz * wx * dot
                        else:
                            gty -= wz * wx * dot
                        if dz == 1:
                            gtz += wy * wx * dot
                        else:
                            gtz -= wy * wx * dot
        if NEED_X:
            s = scale.to(tl.float32)
            tl.atomic_add(grad_x_ptr + idx * 3, s * gtx, mask=mask, sem="relaxed")
            tl.atomic_add(grad_x_ptr + idx * 3 + 1, s * gty, mask=mask, sem="relaxed")
            tl.atomic_add(grad_x_ptr + idx * 3 + 2, s * gtz, mask=mask, sem="relaxed")


_KERNELS: dict[bool, tuple[Any, Any]] = {}


def _kernels(interpret: bool) -> tuple[Any, Any]:
    """(forward, backward) kernels: compiled (``triton.jit``) or run by Triton's interpreter (CPU tensors).

    Built on first use and explicitly, so CPU tests get the interpreter and CUDA calls the compiler in one
    process, whatever TRITON_INTERPRET says at import time. The kernels call the device functions
    ``_program_level``, ``_level_cells`` and ``_corner`` by name: each mode's kernels are bound to that mode's
    versions of them (``triton.jit`` functions, or interpreted ones), in a namespace of their own.
    """
    if triton is None:
        raise RuntimeError(f"Triton is not importable ({_TRITON_IMPORT_ERROR}).")
    if interpret not in _KERNELS:
        if interpret:
            from triton.runtime.interpreter import InterpretedFunction as wrap
        else:
            wrap = triton.jit
        scope = dict(globals())
        for helper in (_program_level, _level_cells, _corner):
            scope[helper.__name__] = wrap(_bound(helper, scope))
        _KERNELS[interpret] = (wrap(_bound(_hash_grid_fwd, scope)), wrap(_bound(_hash_grid_bwd, scope)))
    return _KERNELS[interpret]


def _bound(fn: Any, scope: dict[str, Any]) -> Any:
    """``fn`` (same code, source and annotations) resolving its global names in ``scope``. The annotations carry
    ``tl.constexpr``: without them the compiler takes ``BLOCK`` for a runtime integer, which ``tl.arange`` rejects
    (the interpreter does not mind)."""
    bound = types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__, fn.__closure__)
    bound.__qualname__, bound.__doc__ = fn.__qualname__, fn.__doc__
    bound.__annotations__, bound.__kwdefaults__ = dict(fn.__annotations__), fn.__kwdefaults__
    return bound


class TritonLevels:
    """Per-level constants as [L] tensors on one device (built once per levels and device).

    Args:
        levels: ``GridLevel`` entries (from ``hash_grid.grid_levels``).
        device: where the kernels run.
    """

    def __init__(self, levels: Sequence[Any], device: torch.device) -> None:
        self.n_levels = len(levels)
        self.scale = torch.tensor([lv.scale for lv in levels], dtype=torch.float64, device=device)
        self.resolution = torch.tensor([lv.resolution for lv in levels], dtype=torch.int32, device=device)
        self.table_size = torch.tensor([lv.table_size for lv in levels], dtype=torch.int32, device=device)
        self.offset = torch.tensor([lv.offset for lv in levels], dtype=torch.int64, device=device)
        self.dense = torch.tensor([int(lv.dense) for lv in levels], dtype=torch.int32, device=device)
        # R^2 must fit uint32 for dense levels (R^3 <= T <= 2^30 guarantees it); tables are int32-sized.
        if max(lv.table_size for lv in levels) >= 2**31:
            raise ValueError("a level table of 2^31 entries or more is not supported.")

    def args(self) -> tuple[Tensor, ...]:
        return self.scale, self.resolution, self.table_size, self.offset, self.dense


_LEVELS_CACHE: dict[tuple[tuple[Any, ...], str], TritonLevels] = {}


def _launch_config(x: Tensor, block: int | None) -> tuple[bool, int]:
    interpret = not x.is_cuda
    return interpret, block or (INTERPRETER_BLOCK if interpret else CUDA_BLOCK)


class _TritonHashGridFunction(torch.autograd.Function):
    """Forward saves only ``x`` and ``params``; backward recomputes every corner (like tcnn)."""

    @staticmethod
    def forward(ctx, x, params, lt, features_per_level, block):  # type: ignore[override]
        ctx.save_for_backward(x, params)
        ctx.lt, ctx.features_per_level, ctx.block = lt, features_per_level, block
        interpret, block = _launch_config(x, block)
        n, f = x.shape[0], features_per_level
        out = torch.empty((n, lt.n_levels * f), dtype=torch.float32, device=x.device)
        if n > 0:
            fwd, _ = _kernels(interpret)
            grid = (triton.cdiv(n, block), lt.n_levels)
            fwd[grid](x, params, out, *lt.args(), n, lt.n_levels * f, F=f, BLOCK=block)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        x, params = ctx.saved_tensors
        lt, f = ctx.lt, ctx.features_per_level
        need_x, need_params = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_x = torch.zeros_like(x) if need_x else None
        grad_params = torch.zeros_like(params) if need_params else None
        n = x.shape[0]
        if n > 0 and (need_x or need_params):
            interpret, block = _launch_config(x, ctx.block)
            _, bwd = _kernels(interpret)
            grid = (triton.cdiv(n, block), lt.n_levels)
            bwd[grid](
                x, params, grad_out.float().contiguous(),
                grad_params if need_params else params,  # unused pointer when not needed
                grad_x if need_x else x,
                *lt.args(), n, lt.n_levels * f,
                F=f, BLOCK=block, NEED_PARAMS=bool(need_params), NEED_X=bool(need_x),
            )  # fmt: skip
        return grad_x, grad_params, None, None, None


def hash_grid_triton(
    x: Tensor,
    params: Tensor,
    levels: Sequence[Any],
    features_per_level: int,
    chunk_size: int = 1 << 16,
    block: int | None = None,
) -> Tensor:
    """:func:`~ilov3splat_ns.kernels.hash_grid.hash_grid_reference` as Triton kernels (same arguments and result,
    up to the summation order of the 8 corners), differentiable in ``x`` and ``params``.

    Args:
        x: [N, 3] positions, expected in [0, 1] (evaluated in float32).
        params: [n_params] float32 flat tables, laid out [level][entry][feature].
        levels: from ``hash_grid.grid_levels``.
        features_per_level: F, one of 1, 2, 4, 8.
        chunk_size: ignored (the kernels need no temporaries); accepted for the reference's call signature.
        block: points per program; None: 128 on CUDA, 1024 in the interpreter.

    Returns:
        [N, L * F] float32 features, level-major.
    """
    del chunk_size
    if triton is None:
        raise RuntimeError(f"Triton is not importable ({_TRITON_IMPORT_ERROR}).")
    if features_per_level not in TRITON_FEATURES_PER_LEVEL:
        raise ValueError(f"features_per_level must be one of {TRITON_FEATURES_PER_LEVEL}.")
    if params.dtype != torch.float32 or x.device != params.device:
        raise ValueError(
            f"params must be float32 on the device of x (got {params.dtype} on {params.device}, x on {x.device})."
        )
    key = (tuple(levels), str(x.device))
    lt = _LEVELS_CACHE.get(key)
    if lt is None:
        lt = _LEVELS_CACHE[key] = TritonLevels(levels, x.device)
    return _TritonHashGridFunction.apply(x.float().contiguous(), params.contiguous(), lt, features_per_level, block)
