"""Multi-resolution hash-grid encoding (Instant-NGP) with tiny-cuda-nn's exact conventions (docs/method.md §3).

The language field evaluates the encoding at each Gaussian's mean, contracted and normalised to [0, 1]^3
(:func:`contract_to_unit_cube`). Three implementations share one parameter tensor:

- the pure-PyTorch reference (always available, CPU or GPU; the CPU path),
- Triton kernels (``hash_grid_triton.py``; the CUDA path, or CPU through Triton's interpreter for tests), and
- ``tinycudann.Encoding`` (only when importable and the input is on CUDA).

Both store one flat ``params`` tensor laid out exactly as tcnn's ``GridEncodingTemplated`` stores it, so a
state_dict written by one loads into the other. tcnn's conventions, read from its source
(``include/tiny-cuda-nn/encodings/grid.h``, ``common_device.h``), for level ``l``:

- grid scale ``s_l = exp2f(l * log2f(per_level_scale)) * base_resolution - 1`` (float32), resolution
  ``R_l = ceil(s_l) + 1`` vertices per axis;
- table entries ``T_l = min(next_multiple(R_l^3, 8), 2^log2_hashmap_size)``; params ``sum_l T_l * F`` stored
  ``[level][entry][feature]``;
- position ``p = fmaf(s_l, x, 0.5)``, vertex ``floor(p)``, trilinear weights from ``p - floor(p)``;
- vertex index: dense ``i + j R + k R^2`` when ``R^3 <= T_l`` (coarse levels), else the coherent prime hash
  ``i * 1 ^ j * 2654435761 ^ k * 805459861`` (uint32); both taken ``mod T_l``;
- output ``[N, L * F]``, level-major (``out[:, l * F + f]``); init uniform in ``[-1e-4, 1e-4]``.

docs/hash_grid.md lists what was checked against tcnn's source, what was not, and how nerfstudio's torch
fallback differs.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, Literal, Optional, Sequence, Tuple, Type

import numpy as np
import torch
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.kernels import hash_grid_triton

COHERENT_PRIMES = (1, 2654435761, 805459861)
"""tcnn's default ``CoherentPrime`` hash factors for x, y, z (1 keeps neighbouring x in one cache line)."""
TCNN_INIT_SCALE = 1e-4
"""tcnn initialises every grid parameter uniform in [-1e-4, 1e-4]."""
TCNN_FEATURES_PER_LEVEL = (1, 2, 4, 8)
"""The per-level feature counts tcnn compiles its grid kernels for."""

_UINT32 = 0xFFFFFFFF


class HashGridConfigError(Ilov3SplatError):
    """A hash-grid configuration or input is invalid."""


# --------------------------------------------------------------------------------------------------------------
# Configuration and level layout
# --------------------------------------------------------------------------------------------------------------


@dataclass
class HashGridConfig(InstantiateConfig):
    """One multi-resolution hash grid (tcnn ``HashGrid``)."""

    _target: Type = field(default_factory=lambda: HashGridEncoding)
    num_levels: int = 12
    """Number of grid levels L."""
    features_per_level: int = 4
    """Features F stored per table entry (tcnn supports 1, 2, 4, 8)."""
    log2_hashmap_size: int = 19
    """log2 of the largest table T of one level; coarser levels whose dense grid is smaller use fewer entries."""
    base_resolution: int = 16
    """Resolution of level 0 (tcnn's base_resolution: grid scale base_resolution - 1)."""
    max_resolution: int = 128
    """Resolution of the finest level; only used to derive per_level_scale when that is None."""
    per_level_scale: Optional[float] = None
    """Growth factor between levels; None derives exp(log(max/base)/(L-1)) like nerfstudio's HashEncoding."""
    interpolation: Literal["Linear"] = "Linear"
    """Interpolation between the 8 vertices of a cell (only tcnn's "Linear" is implemented)."""
    implementation: Literal["auto", "tcnn", "triton", "torch", "reference"] = "auto"
    """auto: on CUDA tcnn if importable, else Triton, else the torch reference; the reference on CPU. reference
    (alias torch): always the torch reference; triton: the Triton kernels (CPU tensors run them in Triton's
    interpreter: exact but slow, for tests)."""
    tcnn_dtype: Literal["auto", "float16", "float32"] = "auto"
    """Precision tcnn evaluates in; auto is tcnn's preferred one (float16 on most GPUs, see docs/hash_grid.md)."""
    init_scale: float = TCNN_INIT_SCALE
    """Parameters are initialised uniform in [-init_scale, init_scale]."""
    chunk_size: int = 1 << 16
    """Points processed at once by the torch reference (bounds its temporary memory: ~8 * 50 bytes a point). An input
    of at most this many points keeps its corners for the backward (~100 bytes a point and level) instead of
    recomputing them."""

    def resolved_per_level_scale(self) -> float:
        """The growth factor between levels, as handed to tcnn."""
        if self.per_level_scale is not None:
            return float(self.per_level_scale)
        if self.num_levels == 1:
            return 1.0
        return float(np.exp((np.log(self.max_resolution) - np.log(self.base_resolution)) / (self.num_levels - 1)))

    @property
    def out_dim(self) -> int:
        """Width of the encoding, L * F."""
        return self.num_levels * self.features_per_level

    def validate(self) -> None:
        """Raises :class:`HashGridConfigError` naming the bad field."""

        def bad(name: str, why: str) -> HashGridConfigError:
            return HashGridConfigError(f"HashGridConfig.{name} = {getattr(self, name)!r} {why}")

        if not 1 <= self.num_levels <= 128:
            raise bad("num_levels", "must be in [1, 128] (tcnn's MAX_N_LEVELS)")
        if self.features_per_level not in TCNN_FEATURES_PER_LEVEL:
            raise bad("features_per_level", f"must be one of {TCNN_FEATURES_PER_LEVEL} (what tcnn compiles)")
        if not 1 <= self.log2_hashmap_size <= 30:
            raise bad("log2_hashmap_size", "must be in [1, 30]")
        if self.base_resolution < 2:
            raise bad("base_resolution", "must be >= 2 (the level-0 grid needs at least one cell)")
        if self.per_level_scale is None and self.max_resolution < self.base_resolution:
            raise bad("max_resolution", f"must be >= base_resolution ({self.base_resolution})")
        if self.per_level_scale is not None and not self.per_level_scale >= 1.0:
            raise bad("per_level_scale", "must be >= 1 (levels go from coarse to fine)")
        if self.interpolation != "Linear":
            raise bad("interpolation", 'is not implemented; use "Linear"')
        if self.implementation not in ("auto", "tcnn", "triton", "torch", "reference"):
            raise bad("implementation", 'must be "auto", "tcnn", "triton", "torch" or "reference"')
        if self.tcnn_dtype not in ("auto", "float16", "float32"):
            raise bad("tcnn_dtype", 'must be "auto", "float16" or "float32"')
        if not self.init_scale >= 0.0:
            raise bad("init_scale", "must be >= 0")
        if self.chunk_size < 1:
            raise bad("chunk_size", "must be >= 1")


@dataclass(frozen=True)
class GridLevel:
    """Geometry and storage of one level, as tcnn computes them."""

    scale: float
    """Grid scale s (float32 value): position p = s * x + 0.5 in vertex units."""
    resolution: int
    """Vertices per axis R = ceil(s) + 1 (the stride of dense indexing)."""
    table_size: int
    """Entries T of this level's table: min(next_multiple(R^3, 8), 2^log2_hashmap_size)."""
    offset: int
    """Index of this level's first entry in the concatenated tables (params offset = offset * F)."""
    dense: bool
    """True when R^3 <= T: vertices are indexed i + j R + k R^2 instead of hashed."""


def _f32(value: float) -> float:
    return float(np.float32(value))


def tcnn_grid_scale(level: int, per_level_scale: float, base_resolution: int) -> float:
    """tcnn's ``grid_scale``: ``exp2f(level * log2f(per_level_scale)) * base_resolution - 1`` in float32.

    The final multiply-subtract is rounded once (nvcc contracts it into an FMA); for a power-of-two base
    resolution the product is exact, so it makes no difference there.
    """
    log2_scale = np.float32(np.log2(np.float32(per_level_scale)))
    growth = np.exp2(np.float32(level) * log2_scale).astype(np.float32)
    return _f32(float(growth) * float(base_resolution) - 1.0)


def grid_levels(config: HashGridConfig) -> Tuple[GridLevel, ...]:
    """Per-level scale, resolution, table size and offset, following tcnn's ``GridEncodingTemplated``."""
    config.validate()
    per_level_scale = config.resolved_per_level_scale()
    max_table = 1 << config.log2_hashmap_size
    max_params = _UINT32 // 2  # tcnn caps a level's dense size at UINT32_MAX / 2 before rounding
    levels: List[GridLevel] = []
    offset = 0
    for level in range(config.num_levels):
        scale = tcnn_grid_scale(level, per_level_scale, config.base_resolution)
        resolution = int(math.ceil(scale)) + 1
        dense_size = resolution**3
        table_size = max_params if dense_size > max_params else dense_size
        table_size = -(-table_size // 8) * 8  # aligned memory accesses
        table_size = min(table_size, max_table)
        levels.append(GridLevel(scale, resolution, table_size, offset, dense_size <= table_size))
        offset += table_size
    return tuple(levels)


def tcnn_n_params(config: HashGridConfig) -> int:
    """Number of grid parameters tcnn allocates for this config: F * sum of level table sizes."""
    levels = grid_levels(config)
    return (levels[-1].offset + levels[-1].table_size) * config.features_per_level


# --------------------------------------------------------------------------------------------------------------
# Pure-PyTorch reference
# --------------------------------------------------------------------------------------------------------------


def _mul_uint32(values: Tensor, factor: int) -> Tensor:
    """``(values * factor) mod 2^32`` for int64 ``values`` in [0, 2^32) without overflowing int64."""
    high, low = factor >> 16, factor & 0xFFFF
    return (values * low + (((values * high) & 0xFFFF) << 16)) & _UINT32


def _level_corners(x: Tensor, level: GridLevel) -> Tuple[Tensor, Tensor, Tensor]:
    """Table rows and trilinear weights of the 8 cell corners of each point at one level.

    Args:
        x: [n, 3] float32 positions.
        level: the level.

    Returns:
        rows: [n, 2, 2, 2] int64 row in the level's table, corners ordered [z][y][x] (corner c = 4 dz + 2 dy + dx,
            tcnn's loop order).
        weights: [n, 2, 2, 2] float32 trilinear weights, multiplied in tcnn's order ((w_x * w_y) * w_z).
        axis_weights: [n, 3, 2] float32, the per-axis weights (1 - t, t).
    """
    # fmaf(scale, x, 0.5): the float32 product is exact in float64, so one rounding to float32 matches the FMA
    pos = (x.double() * level.scale + 0.5).float()
    vertex = torch.floor(pos)
    frac = pos - vertex  # exact in float32
    # (uint32)(int)floor(p): points outside [0, 1] wrap around like tcnn's unsigned arithmetic
    lo = vertex.long() & _UINT32
    hi = (lo + 1) & _UINT32
    ix, iy, iz = (torch.stack([lo[:, d], hi[:, d]], dim=-1) for d in range(3))  # [n, 2] each
    if level.dense:
        stride_y = level.resolution
        stride_z = level.resolution * level.resolution
        rows = ix[:, None, None, :] + (iy * stride_y)[:, None, :, None] + (iz * stride_z)[:, :, None, None]
        rows = rows & _UINT32
    else:
        hy = _mul_uint32(iy, COHERENT_PRIMES[1])
        hz = _mul_uint32(iz, COHERENT_PRIMES[2])
        rows = ix[:, None, None, :] ^ hy[:, None, :, None] ^ hz[:, :, None, None]
    size = level.table_size
    # hashed levels have 2^k entries: the remainder is a mask (int64 `%` is several times slower on the CPU)
    rows = rows & (size - 1) if (size & (size - 1)) == 0 else rows % size
    axis_weights = torch.stack([1.0 - frac, frac], dim=-1)  # [n, 3, 2]
    wx, wy, wz = axis_weights[:, 0], axis_weights[:, 1], axis_weights[:, 2]
    weights = (wx[:, None, None, :] * wy[:, None, :, None]) * wz[:, :, None, None]
    return rows, weights, axis_weights


def _level_tables(params: Tensor, levels: Sequence[GridLevel], features_per_level: int) -> List[Tensor]:
    """Views [T_l, F] of each level's table inside the flat ``params``."""
    f = features_per_level
    return [params[lv.offset * f : (lv.offset + lv.table_size) * f].view(lv.table_size, f) for lv in levels]


def _trilinear_position_grad(dot: Tensor, axis_weights: Tensor) -> Tensor:
    """d(sum_c w_c <value_c, g>) / dt for trilinear weights, per axis.

    Args:
        dot: [..., 2, 2, 2] ``<value_c, g>`` per corner, indexed [z][y][x].
        axis_weights: [..., 3, 2] per-axis (1 - t, t).

    Returns:
        [..., 3] derivative along x, y, z in cell units (multiply by the level's scale for d/dx).
    """
    # d w_c / d t_d = ±(product of the other two axes' weights)
    wx, wy, wz = axis_weights[..., 0, :], axis_weights[..., 1, :], axis_weights[..., 2, :]
    d_x = ((dot[..., 1] - dot[..., 0]) * wz[..., :, None] * wy[..., None, :]).sum((-2, -1))
    d_y = ((dot[..., 1, :] - dot[..., 0, :]) * wz[..., :, None] * wx[..., None, :]).sum((-2, -1))
    d_z = ((dot[..., 1, :, :] - dot[..., 0, :, :]) * wy[..., :, None] * wx[..., None, :]).sum((-2, -1))
    return torch.stack([d_x, d_y, d_z], dim=-1)


class _HashGridFunction(torch.autograd.Function):
    """Forward and backward of the reference. An input of one chunk keeps its corners (rows and weights) for the
    backward; a longer one has the backward recompute them chunk by chunk (like tcnn) to keep memory low."""

    @staticmethod
    def forward(ctx, x, params, levels, features_per_level, chunk_size):  # type: ignore[override]
        ctx.levels, ctx.features_per_level, ctx.chunk_size = levels, features_per_level, chunk_size
        f = features_per_level
        out = x.new_empty((x.shape[0], len(levels) * f), dtype=params.dtype)
        tables = _level_tables(params, levels, f)
        kept = []
        for start in range(0, x.shape[0], chunk_size):
            xc = x[start : start + chunk_size]
            n = xc.shape[0]
            for l, (level, table) in enumerate(zip(levels, tables)):
                corners = _level_corners(xc, level)
                rows, weights, _ = corners
                # gather and weighted sum of the 8 corners in one kernel (a broadcast multiply over F = 1-8
                # features is slow on the CPU)
                out[start : start + n, l * f : (l + 1) * f] = torch.nn.functional.embedding_bag(
                    rows.reshape(n, 8), table, per_sample_weights=weights.reshape(n, 8).to(params.dtype), mode="sum"
                )
                if x.shape[0] <= chunk_size:
                    kept.append(corners)
        ctx.save_for_backward(x, params)
        ctx.kept_corners = kept  # [] when the backward recomputes them
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        x, params = ctx.saved_tensors
        levels, f, chunk_size = ctx.levels, ctx.features_per_level, ctx.chunk_size
        kept, ctx.kept_corners = ctx.kept_corners, None
        need_x, need_params = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_x = torch.zeros_like(x) if need_x else None
        grad_params = torch.zeros_like(params) if need_params else None
        tables = _level_tables(params, levels, f)
        grad_tables = _level_tables(grad_params, levels, f) if need_params else [None] * len(levels)
        grad_out = grad_out.to(params.dtype)
        for start in range(0, x.shape[0], chunk_size):
            xc = x[start : start + chunk_size]
            n = xc.shape[0]
            for l, (level, table, grad_table) in enumerate(zip(levels, tables, grad_tables)):
                rows, weights, axis_weights = kept[l] if kept else _level_corners(xc, level)
                g = grad_out[start : start + n, l * f : (l + 1) * f]  # [n, F]
                if need_params:
                    contrib = weights.reshape(n, 8, 1).to(params.dtype) * g[:, None, :]
                    grad_table.index_add_(0, rows.reshape(-1), contrib.reshape(-1, f))
                if need_x:
                    # dL/dx_d = s * sum_corners (d w_c / d t_d) <value_c, g>
                    corner_values = table.index_select(0, rows.reshape(-1)).view(n, 8, f)
                    dot = torch.bmm(corner_values, g[:, :, None]).view(n, 2, 2, 2).to(x.dtype)  # [z][y][x]
                    grad_x[start : start + n] += level.scale * _trilinear_position_grad(dot, axis_weights)
        return grad_x, grad_params, None, None, None


def hash_grid_reference(
    x: Tensor,
    params: Tensor,
    levels: Sequence[GridLevel],
    features_per_level: int,
    chunk_size: int = 1 << 16,
) -> Tensor:
    """Evaluates the encoding with tcnn's conventions in plain PyTorch (any device), differentiable in both inputs.

    Args:
        x: [N, 3] positions, expected in [0, 1] (evaluated in float32, as tcnn does).
        params: [n_params] flat tables, laid out [level][entry][feature].
        levels: from :func:`grid_levels`.
        features_per_level: F.
        chunk_size: points per level processed at once; memory is O(chunk_size * 8 * F) beyond the output.

    Returns:
        [N, L * F] features in params' dtype, level-major.
    """
    return _HashGridFunction.apply(x.float(), params, tuple(levels), features_per_level, chunk_size)


# --------------------------------------------------------------------------------------------------------------
# tinycudann
# --------------------------------------------------------------------------------------------------------------

_TCNN_MODULE: Any = None
_TCNN_IMPORT_ERROR: Optional[str] = None
_TRITON_RUNTIME_ERROR: str | None = None
"""Set when the Triton kernels failed under implementation='auto' (that process then uses the torch reference)."""


def _import_tcnn() -> Any:
    """tinycudann, or None when it cannot be imported (not installed, or no CUDA: its import raises then)."""
    global _TCNN_MODULE, _TCNN_IMPORT_ERROR
    if _TCNN_MODULE is None and _TCNN_IMPORT_ERROR is None:
        try:
            import tinycudann  # type: ignore[import-not-found]

            _TCNN_MODULE = tinycudann
        except Exception as error:  # ImportError, or EnvironmentError raised by tinycudann without CUDA
            _TCNN_IMPORT_ERROR = f"{type(error).__name__}: {error}"
    return _TCNN_MODULE


def tcnn_available() -> bool:
    """True when tinycudann imports and torch sees a CUDA device."""
    return torch.cuda.is_available() and _import_tcnn() is not None


def _tcnn_dtype(name: str) -> Optional[torch.dtype]:
    return {"auto": None, "float16": torch.float16, "float32": torch.float32}[name]


# --------------------------------------------------------------------------------------------------------------
# Modules
# --------------------------------------------------------------------------------------------------------------


class HashGridEncoding(nn.Module):
    """Multi-resolution hash encoding ``[N, 3] in [0, 1] -> [N, L * F]``.

    The only parameter, ``params`` ([n_params], float32), has tcnn's name, shape and layout, so state_dicts move
    between the torch reference and ``tinycudann.Encoding`` unchanged. tcnn is used for CUDA inputs when allowed
    and importable; any other input (CPU tensors, or no tinycudann) goes through the reference with the same
    parameters. Without tcnn, CUDA inputs go through the Triton kernels (``implementation="auto"`` or
    ``"triton"``), which use the same parameters and arithmetic.

    Args:
        config: the grid's configuration.
    """

    def __init__(self, config: HashGridConfig) -> None:
        super().__init__()
        self.config = config
        self.levels = grid_levels(config)  # validates the config
        self.features_per_level = config.features_per_level
        self.n_params = tcnn_n_params(config)
        self.params = nn.Parameter(torch.empty(self.n_params, dtype=torch.float32))
        self.reset_parameters()
        # Kept off the module tree so that state_dict holds `params` only; created on the first CUDA forward.
        self._tcnn_encoding: Any = None
        self._tcnn_allowed = config.implementation in ("auto", "tcnn")
        if config.implementation == "tcnn" and not tcnn_available():
            reason = _TCNN_IMPORT_ERROR or "torch sees no CUDA device"
            warnings.warn(
                f"implementation='tcnn' but tinycudann is unusable ({reason}); "
                f"using the pure-PyTorch reference (same parameters, slower).",
                stacklevel=2,
            )
        if config.implementation == "triton" and hash_grid_triton.triton_import_error() is not None:
            warnings.warn(
                f"implementation='triton' but Triton does not import "
                f"({hash_grid_triton.triton_import_error()}); using the pure-PyTorch reference (same parameters).",
                stacklevel=2,
            )

    @property
    def out_dim(self) -> int:
        """Width of the encoding, L * F."""
        return self.config.out_dim

    def reset_parameters(self) -> None:
        """Uniform in [-init_scale, init_scale], tcnn's distribution (not its pcg32 random stream)."""
        with torch.no_grad():
            self.params.uniform_(-self.config.init_scale, self.config.init_scale)

    def level_table(self, level: int) -> Tensor:
        """View [T_l, F] of one level's table inside ``params``."""
        return _level_tables(self.params, self.levels[level : level + 1], self.features_per_level)[0]

    def tcnn_encoding_config(self) -> Dict[str, Any]:
        """The ``encoding_config`` dict for ``tinycudann.Encoding`` that allocates the same parameters."""
        cfg = self.config
        return {
            "otype": "HashGrid",
            "type": "Hash",
            "hash": "CoherentPrime",
            "n_levels": cfg.num_levels,
            "n_features_per_level": cfg.features_per_level,
            "log2_hashmap_size": cfg.log2_hashmap_size,
            "base_resolution": cfg.base_resolution,
            "per_level_scale": cfg.resolved_per_level_scale(),
            "interpolation": cfg.interpolation,
        }

    def _uses_tcnn(self, x: Tensor) -> bool:
        return self._tcnn_allowed and x.is_cuda and tcnn_available()

    def _uses_triton(self, x: Tensor) -> bool:
        impl = self.config.implementation
        if impl == "triton":
            return hash_grid_triton.triton_available(x.device)
        # auto on CUDA without tcnn: Triton, unless its first compile failed (then the torch reference)
        return impl == "auto" and x.is_cuda and _TRITON_RUNTIME_ERROR is None and hash_grid_triton.triton_available()

    def _triton_forward(self, x: Tensor) -> Tensor:
        global _TRITON_RUNTIME_ERROR
        args = (x, self.params, self.levels, self.features_per_level)
        if self.config.implementation == "triton":
            return hash_grid_triton.hash_grid_triton(*args)
        try:
            return hash_grid_triton.hash_grid_triton(*args)
        except hash_grid_triton.TRITON_ERRORS as error:  # a GPU/driver Triton cannot compile for
            _TRITON_RUNTIME_ERROR = hash_grid_triton.error_summary(error)
            warnings.warn(
                f"the Triton hash-grid kernels failed ({_TRITON_RUNTIME_ERROR}); using the torch "
                f"reference from now on (pass implementation='triton' to see the error).",
                stacklevel=3,
            )
            return hash_grid_reference(*args, self.config.chunk_size)

    def _tcnn_forward(self, x: Tensor) -> Tensor:
        if self._tcnn_encoding is None:
            tcnn = _import_tcnn()
            with torch.cuda.device(x.device):
                encoding = tcnn.Encoding(3, self.tcnn_encoding_config(), dtype=_tcnn_dtype(self.config.tcnn_dtype))
            if encoding.params.numel() != self.n_params:
                raise RuntimeError(
                    f"tinycudann allocated {encoding.params.numel()} grid parameters, the reference "
                    f"layout has {self.n_params}; this tinycudann version lays the grid out differently."
                )
            self._tcnn_encoding = encoding
        if self._tcnn_encoding.params is not self.params:
            # tcnn's Module.forward reads `self.params`: point it at ours, so both paths train one tensor
            self._tcnn_encoding.params = self.params
        return self._tcnn_encoding(x.float()).to(self.params.dtype)

    def forward(self, x: Tensor) -> Tensor:
        """Encodes positions.

        Args:
            x: [..., 3] positions in [0, 1] (not clamped: tcnn does not clamp either).

        Returns:
            [..., L * F] features, level-major.
        """
        if x.ndim < 1 or x.shape[-1] != 3 or not x.is_floating_point():
            raise HashGridConfigError(
                f"HashGridEncoding input must be a float tensor [..., 3], got "
                f"{tuple(x.shape)} {x.dtype}; pass contracted positions from contract_to_unit_cube()."
            )
        if x.device != self.params.device:
            raise HashGridConfigError(
                f"HashGridEncoding input is on {x.device} but its params are on "
                f"{self.params.device}; move the module or the positions."
            )
        lead = x.shape[:-1]
        flat = x.reshape(-1, 3)
        if self._uses_tcnn(flat):
            out = self._tcnn_forward(flat)
        elif self._uses_triton(flat):
            out = self._triton_forward(flat)
        else:
            out = hash_grid_reference(flat, self.params, self.levels, self.features_per_level, self.config.chunk_size)
        return out.reshape(*lead, self.out_dim)
