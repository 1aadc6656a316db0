"""Hash-grid encoding: the torch reference against an independent brute force written from tcnn's formulas.

The brute force below loops over points, levels and the 8 corners with Python integers; it shares no code with
ilov3splat_ns/kernels/hash_grid.py. The last test (GPU only, skipped elsewhere) compiles a line-by-line
transcription of tcnn's ``kernel_grid`` with ``--use_fast_math`` and compares against it.
"""

from __future__ import annotations

import dataclasses
import io
import math
import warnings

import numpy as np
import pytest
import torch

from ilov3splat_ns.fields.encoding import (
    MultiGridConfig,
    MultiGridEncoding,
    contract_to_unit_cube,
    ilov3splat_language_grids,
)
from ilov3splat_ns.fields.mlp import make_mlp
from ilov3splat_ns.kernels.hash_grid import (
    HashGridConfig,
    HashGridConfigError,
    HashGridEncoding,
    grid_levels,
    hash_grid_reference,
    tcnn_available,
    tcnn_n_params,
)

M32 = 0xFFFFFFFF
P1, P2 = 2654435761, 805459861

# Level 0: scale 4 (R 5, 125 -> 128 entries, dense); level 1: scale 6.5 (R 8, dense, and floor(6.5 + 0.5) + 1 = 8
# = R so x near 1 wraps into the next row); level 2: scale 10.25 (R 12, dense); level 3: scale 15.875 (R 17,
# 4913 > 4096: hashed).
CFG_DENSE_AND_HASHED = dict(
    num_levels=4, features_per_level=4, log2_hashmap_size=12, base_resolution=5, per_level_scale=1.5
)
# Level 0 dense (R 4), levels 1-3 hashed into 1024 entries.
CFG_MOSTLY_HASHED = dict(num_levels=4, features_per_level=2, log2_hashmap_size=10, base_resolution=4, max_resolution=64)
# All levels hashed, one feature.
CFG_ALL_HASHED = dict(num_levels=2, features_per_level=1, log2_hashmap_size=8, base_resolution=16, max_resolution=40)


# ------------------------------------------------------------------------------------------------------------
# Independent brute force
# ------------------------------------------------------------------------------------------------------------


def brute_layout(L, F, log2, base, pls):
    """[(scale, R, T, offset)] from tcnn's formulas: float32 scale, R = ceil + 1, T = min(ceil8(R^3), 2^log2)."""
    out, offset = [], 0
    for level in range(L):
        growth = np.exp2(np.float32(level) * np.float32(np.log2(np.float32(pls)))).astype(np.float32)
        scale = float(np.float32(float(growth) * base - 1.0))
        res = math.ceil(scale) + 1
        table = min((res**3 + 7) // 8 * 8, 2**log2)
        out.append((scale, res, table, offset))
        offset += table
    return out, offset * F


def brute_pls(cfg):
    if cfg.get("per_level_scale") is not None:
        return cfg["per_level_scale"]
    return math.exp((math.log(cfg["max_resolution"]) - math.log(cfg["base_resolution"])) / (cfg["num_levels"] - 1))


def brute_row(corner, res, table):
    if res**3 <= table:
        idx = corner[0] + corner[1] * res + corner[2] * res * res
    else:
        idx = (corner[0] * 1) ^ ((corner[1] * P1) & M32) ^ ((corner[2] * P2) & M32)
    return (idx & M32) % table


def brute_force(cfg, points, params, grad_out=None):
    """Encodes points one by one; with grad_out also returns d(sum(out * grad_out))/d(params) and /d(points)."""
    L, F = cfg["num_levels"], cfg["features_per_level"]
    layout, _ = brute_layout(L, F, cfg["log2_hashmap_size"], cfg["base_resolution"], brute_pls(cfg))
    params = np.asarray(params, dtype=np.float64)
    out = np.zeros((len(points), L * F))
    d_params = np.zeros_like(params)
    d_points = np.zeros((len(points), 3))
    for n, point in enumerate(points):
        for level, (scale, res, table, offset) in enumerate(layout):
            pos = [float(np.float32(float(np.float32(c)) * scale + 0.5)) for c in point]
            base = [math.floor(p) for p in pos]
            t = [p - b for p, b in zip(pos, base)]
            for c in range(8):
                bits = [(c >> d) & 1 for d in range(3)]
                corner = [b + bit for b, bit in zip(base, bits)]
                factors = [t[d] if bits[d] else 1.0 - t[d] for d in range(3)]
                weight = factors[0] * factors[1] * factors[2]
                row = brute_row(corner, res, table)
                entry = (offset + row) * F
                value = params[entry : entry + F]
                out[n, level * F : (level + 1) * F] += weight * value
                if grad_out is not None:
                    g = grad_out[n, level * F : (level + 1) * F]
                    d_params[entry : entry + F] += weight * g
                    for d in range(3):
                        others = np.prod([factors[k] for k in range(3) if k != d])
                        sign = 1.0 if bits[d] else -1.0
                        d_points[n, d] += scale * sign * others * float(value @ g)
    if grad_out is None:
        return out
    return out, d_params, d_points


def special_points():
    """Cube corners, face centres, points on the faces x = 1 and just below 1, and the centre."""
    corners = [[a, b, c] for a in (0.0, 1.0) for b in (0.0, 1.0) for c in (0.0, 1.0)]
    faces = [[0.5, 0.5, 0.0], [0.5, 0.5, 1.0], [1.0, 0.3, 0.7], [0.9999999, 0.999, 0.25], [0.5, 0.5, 0.5]]
    return np.array(corners + faces, dtype=np.float32)


def random_points(n, seed):
    return np.random.default_rng(seed).random((n, 3), dtype=np.float32)


def encoding_with_random_tables(cfg, seed=0, implementation="torch"):
    torch.manual_seed(seed)
    enc = HashGridEncoding(HashGridConfig(implementation=implementation, **cfg))
    with torch.no_grad():
        enc.params.uniform_(-1.0, 1.0)  # O(1) values so that a wrong corner cannot hide below the tolerance
    return enc


# ------------------------------------------------------------------------------------------------------------
# Layout and parameter count
# ------------------------------------------------------------------------------------------------------------


def test_authors_grids_parameter_counts_match_tcnn_formula():
    fine, coarse = ilov3splat_language_grids()[1], ilov3splat_language_grids()[0]
    levels = grid_levels(coarse)
    # R^3 rounded up to a multiple of 8 (29^3 = 24389 -> 24392, 61^3 = 226981 -> 226984), capped at 2^19
    assert [lv.table_size for lv in levels] == [
        4096,
        8000,
        13824,
        24392,
        42880,
        74088,
        125000,
        226984,
        389024,
        524288,
        524288,
        524288,
    ]
    assert [lv.resolution for lv in levels[:9]] == [16, 20, 24, 29, 35, 42, 50, 61, 73]
    assert [lv.dense for lv in levels] == [True] * 9 + [False] * 3
    assert [lv.offset for lv in levels[:3]] == [0, 4096, 12096]
    assert tcnn_n_params(coarse) == 9_924_608
    # the 128 -> 512 grid is hashed at every level (128^3 > 2^19): 12 full tables
    assert all(not lv.dense for lv in grid_levels(fine))
    assert tcnn_n_params(fine) == 12 * 2**19 * 4 == 25_165_824
    assert HashGridEncoding(coarse).params.numel() == 9_924_608
    multi = MultiGridEncoding(MultiGridConfig())
    assert multi.out_dim == 96
    assert sum(p.numel() for p in multi.parameters()) == 35_090_432


def test_instant_ngp_nerf_grid_size():
    # Instant-NGP's NeRF grid (16 levels, F = 2, 2^19, base 16, desired resolution 2048): 12196240 grid
    # parameters, the size a tcnn-trained instant-ngp snapshot holds.
    cfg = HashGridConfig(
        num_levels=16, features_per_level=2, log2_hashmap_size=19, base_resolution=16, max_resolution=2048
    )
    assert tcnn_n_params(cfg) == 12_196_240


@pytest.mark.parametrize("cfg", [CFG_DENSE_AND_HASHED, CFG_MOSTLY_HASHED, CFG_ALL_HASHED])
def test_layout_matches_brute_force(cfg):
    layout, n_params = brute_layout(
        cfg["num_levels"], cfg["features_per_level"], cfg["log2_hashmap_size"], cfg["base_resolution"], brute_pls(cfg)
    )
    levels = grid_levels(HashGridConfig(**cfg))
    assert [(lv.scale, lv.resolution, lv.table_size, lv.offset) for lv in levels] == layout
    assert tcnn_n_params(HashGridConfig(**cfg)) == n_params


def test_dense_level_resolutions_are_robust_to_exp2_rounding():
    # The GPU evaluates exp2f with --use_fast_math (ex2.approx); a scale within a few ulp of an integer could get
    # a different ceil() there. Only dense levels use R (as index stride), and for the authors' grid their scales
    # are either exact (level 0: exp2(0) = 1) or at least 0.07 from an integer.
    for level in grid_levels(ilov3splat_language_grids()[0]):
        if level.dense:
            distance = abs(level.scale - round(level.scale))
            assert distance == 0.0 or distance > 0.07


def test_per_level_scale_matches_nerfstudio():
    encodings = pytest.importorskip("nerfstudio.field_components.encodings")
    ns = encodings.HashEncoding(
        num_levels=4, min_res=4, max_res=64, log2_hashmap_size=10, features_per_level=2, implementation="torch"
    )
    ours = HashGridConfig(**CFG_MOSTLY_HASHED)
    assert ours.resolved_per_level_scale() == pytest.approx(float(ns.growth_factor), rel=1e-15)
    # nerfstudio's torch fallback differs from tcnn: it allocates L full tables (no dense coarse levels) and
    # scales by floor(base * b^l) instead of base * b^l - 1 (docs/hash_grid.md).
    assert ns.hash_table.numel() == 4 * 1024 * 2 == 8192
    assert tcnn_n_params(ours) == (64 + 3 * 1024) * 2 == 6272
    assert ns.scalings.tolist() == [4.0, 10.0, 25.0, 64.0]
    assert [lv.scale for lv in grid_levels(ours)] == pytest.approx([3.0, 9.0794, 24.398, 63.0], abs=1e-3)


# ------------------------------------------------------------------------------------------------------------
# Forward values
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cfg", [CFG_DENSE_AND_HASHED, CFG_MOSTLY_HASHED, CFG_ALL_HASHED])
def test_reference_matches_brute_force(cfg):
    enc = encoding_with_random_tables(cfg, implementation="reference")
    points = np.concatenate([special_points(), random_points(48, seed=1)])
    expected = brute_force(cfg, points, enc.params.detach().numpy())
    with torch.no_grad():
        got = enc(torch.from_numpy(points)).double().numpy()
    assert got.shape == (len(points), cfg["num_levels"] * cfg["features_per_level"])
    np.testing.assert_allclose(got, expected, rtol=0, atol=2e-6)


def test_wraparound_rows_in_dense_level_are_used():
    # In level 1 of CFG_DENSE_AND_HASHED (scale 6.5, R 8) a point at x = 1 has vertex 7 and corner 8 = R, which
    # tcnn's i + j R + k R^2 maps onto the next row; check the brute force really takes such a corner.
    layout, _ = brute_layout(4, 4, 12, 5, 1.5)
    scale, res, table, _ = layout[1]
    assert (scale, res, table) == (6.5, 8, 512)
    assert math.floor(1.0 * scale + 0.5) + 1 == res


def test_vertex_values_equal_table_entries():
    # base 9: scale 8, so x = (k - 0.5) / 8 lands exactly on vertex k; dense level (9^3 = 729 <= 736 entries)
    enc = encoding_with_random_tables(dict(num_levels=1, features_per_level=2, log2_hashmap_size=10, base_resolution=9))
    assert enc.levels[0].dense and enc.levels[0].scale == 8.0
    table = enc.level_table(0).detach()
    ks = torch.tensor([[1, 1, 1], [8, 1, 3], [2, 7, 8], [8, 8, 8], [5, 4, 6]])
    with torch.no_grad():
        got = enc((ks.float() - 0.5) / 8)
    rows = ks[:, 0] + 9 * ks[:, 1] + 81 * ks[:, 2]
    torch.testing.assert_close(got, table[rows], rtol=0, atol=0)

    # base 33: scale 32, 33^3 > 2^12, so vertices are hashed
    hashed = dict(num_levels=1, features_per_level=4, log2_hashmap_size=12, base_resolution=33)
    enc = encoding_with_random_tables(hashed)
    assert not enc.levels[0].dense and enc.levels[0].scale == 32.0
    table = enc.level_table(0).detach()
    ks = [[1, 2, 3], [32, 17, 5], [30, 31, 32], [7, 7, 7]]
    rows = [((i * 1) ^ ((j * P1) & M32) ^ ((k * P2) & M32)) % 4096 for i, j, k in ks]
    with torch.no_grad():
        got = enc((torch.tensor(ks, dtype=torch.float32) - 0.5) / 32)
    torch.testing.assert_close(got, table[rows], rtol=0, atol=0)


def test_linear_along_an_edge():
    enc = encoding_with_random_tables(dict(num_levels=1, features_per_level=2, log2_hashmap_size=10, base_resolution=9))
    table = enc.level_table(0).detach()
    j, k = 3, 5
    for axis in range(3):
        for t in (0.0, 0.125, 0.25, 0.5, 0.75, 0.875):
            vertex = [2, j, k]
            x = [(v - 0.5) / 8 for v in vertex]
            x[axis] = (vertex[axis] - 0.5 + t) / 8
            step = [1 if d == axis else 0 for d in range(3)]
            row0 = vertex[0] + 9 * vertex[1] + 81 * vertex[2]
            row1 = row0 + step[0] + 9 * step[1] + 81 * step[2]
            with torch.no_grad():
                got = enc(torch.tensor([x]))[0]
            torch.testing.assert_close(got, (1 - t) * table[row0] + t * table[row1], rtol=0, atol=1e-6)


def test_leading_dims_and_chunking_do_not_change_results():
    enc = encoding_with_random_tables(CFG_DENSE_AND_HASHED)
    x = torch.rand(5, 7, 3)
    small = encoding_with_random_tables(CFG_DENSE_AND_HASHED)
    small.config.chunk_size = 4
    with torch.no_grad():
        full = enc(x)
        chunked = small(x.reshape(-1, 3))
    assert full.shape == (5, 7, 16)
    torch.testing.assert_close(full.reshape(-1, 16), chunked, rtol=0, atol=0)


# ------------------------------------------------------------------------------------------------------------
# Gradients
# ------------------------------------------------------------------------------------------------------------


def test_gradient_reaches_exactly_the_touched_entries():
    cfg = CFG_MOSTLY_HASHED
    enc = encoding_with_random_tables(cfg)
    point = np.array([[0.3141, 0.2718, 0.7071]], dtype=np.float32)
    g = np.random.default_rng(3).standard_normal((1, 8))
    _, expected, _ = brute_force(cfg, point, enc.params.detach().numpy(), grad_out=g)
    out = enc(torch.from_numpy(point))
    (out * torch.from_numpy(g).float()).sum().backward()
    grad = enc.params.grad.double().numpy()
    assert set(np.flatnonzero(grad)) == set(np.flatnonzero(expected))
    assert np.count_nonzero(grad) == 4 * 8 * 2  # 8 distinct corners per level (no collision for this point)
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-7)


def test_gradients_match_brute_force():
    cfg = CFG_DENSE_AND_HASHED
    enc = encoding_with_random_tables(cfg, implementation="reference")
    points = np.concatenate([special_points(), random_points(32, seed=4)])
    g = np.random.default_rng(5).standard_normal((len(points), 16))
    _, d_params, d_points = brute_force(cfg, points, enc.params.detach().numpy(), grad_out=g)
    x = torch.from_numpy(points).requires_grad_(True)
    (enc(x) * torch.from_numpy(g).float()).sum().backward()
    np.testing.assert_allclose(enc.params.grad.double().numpy(), d_params, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(x.grad.double().numpy(), d_points, rtol=1e-4, atol=1e-3)


def test_position_gradient_matches_finite_differences():
    enc = encoding_with_random_tables(CFG_DENSE_AND_HASHED)
    x0 = torch.tensor([[0.31, 0.402, 0.325]])
    # no level has a cell boundary within ±eps of x0, so the encoding is trilinear there
    eps = 1e-3
    for level in enc.levels:
        frac = (x0 * level.scale + 0.5) % 1.0
        assert bool(((frac > 0.1) & (frac < 0.9)).all())
    g = torch.randn(1, 16)
    x = x0.clone().requires_grad_(True)
    (enc(x) * g).sum().backward()
    fd = []
    with torch.no_grad():
        for d in range(3):
            step = torch.zeros(1, 3)
            step[0, d] = eps
            fd.append(((enc(x0 + step) - enc(x0 - step)) * g).sum() / (2 * eps))
    torch.testing.assert_close(x.grad[0], torch.stack(fd), rtol=2e-3, atol=2e-3)


# ------------------------------------------------------------------------------------------------------------
# State dict, configuration, fallback
# ------------------------------------------------------------------------------------------------------------


def test_state_dict_round_trip():
    a = encoding_with_random_tables(CFG_DENSE_AND_HASHED, seed=1)
    b = encoding_with_random_tables(CFG_DENSE_AND_HASHED, seed=2)
    state = a.state_dict()
    # tcnn's Encoding module stores exactly one flat float32 tensor named `params`
    assert list(state) == ["params"]
    assert state["params"].shape == (tcnn_n_params(a.config),) and state["params"].dtype == torch.float32
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    b.load_state_dict(torch.load(buffer, weights_only=True))
    x = torch.rand(64, 3)
    with torch.no_grad():
        torch.testing.assert_close(a(x), b(x), rtol=0, atol=0)

    grids = (HashGridConfig(**CFG_ALL_HASHED), HashGridConfig(**CFG_MOSTLY_HASHED))
    multi = MultiGridEncoding(MultiGridConfig(grids=grids))
    assert list(multi.state_dict()) == ["grids.0.params", "grids.1.params"]
    assert multi.out_dim == 2 + 8
    with torch.no_grad():
        out = multi(x)
        torch.testing.assert_close(out[:, :2], multi.grids[0](x), rtol=0, atol=0)
        torch.testing.assert_close(out[:, 2:], multi.grids[1](x), rtol=0, atol=0)


def test_init_distribution_and_tcnn_config():
    enc = HashGridEncoding(HashGridConfig(**CFG_MOSTLY_HASHED))
    values = enc.params.detach()
    assert float(values.abs().max()) <= 1e-4 and float(values.std()) == pytest.approx(1e-4 / math.sqrt(3), rel=0.05)
    cfg = enc.tcnn_encoding_config()
    assert cfg["otype"] == "HashGrid" and cfg["n_levels"] == 4 and cfg["n_features_per_level"] == 2
    assert cfg["per_level_scale"] == pytest.approx(16 ** (1 / 3), rel=1e-12)
    assert cfg["base_resolution"] == 4 and cfg["log2_hashmap_size"] == 10 and cfg["interpolation"] == "Linear"


def test_explicit_tcnn_falls_back_with_one_warning():
    if tcnn_available():
        pytest.skip("tinycudann is usable here")
    with pytest.warns(UserWarning, match="pure-PyTorch reference") as record:
        enc = HashGridEncoding(HashGridConfig(implementation="tcnn", **CFG_ALL_HASHED))
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert enc(torch.rand(3, 3)).shape == (3, 2)


@pytest.mark.parametrize(
    "field_name, value",
    [("features_per_level", 3), ("num_levels", 0), ("interpolation", "Smoothstep"), ("implementation", "cuda")],
)
def test_bad_config_names_the_field(field_name, value):
    with pytest.raises(HashGridConfigError, match=field_name):
        HashGridEncoding(HashGridConfig(**{field_name: value}))


def test_bad_input_shape():
    enc = HashGridEncoding(HashGridConfig(**CFG_ALL_HASHED))
    with pytest.raises(HashGridConfigError, match=r"\[\.\.\., 3\]"):
        enc(torch.rand(4, 2))


# ------------------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------------------


def test_contract_to_unit_cube_linear():
    aabb = torch.tensor([[-1.0, -2.0, 0.0], [1.0, 2.0, 4.0]])
    p = torch.tensor([[-1.0, -2.0, 0.0], [1.0, 2.0, 4.0], [0.0, 0.0, 2.0], [0.5, -1.0, 3.0], [5.0, -9.0, 2.0]])
    expected = torch.tensor([[0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5], [0.75, 0.25, 0.75], [1.0, 0.0, 0.5]])
    torch.testing.assert_close(contract_to_unit_cube(p, aabb), expected)


def test_contract_to_unit_cube_linf_contraction():
    aabb = torch.tensor([[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]])
    # box units: centre 0, face 1 (-> 0.75), L∞ radius 2 (-> 2 - 1/2 = 1.5 -> 0.875), far away (-> 2 -> 1)
    p = torch.tensor([[0.0, 0.0, 0.0], [2.0, 1.0, -1.0], [4.0, 2.0, 0.0], [-2e6, 0.0, 0.0]], requires_grad=True)
    u = contract_to_unit_cube(p, aabb, contract=True)
    # [4, 2, 0] is [2, 1, 0] in box units: L∞ norm 2, contracted to (2 - 1/2) * [1, 0.5, 0] = [1.5, 0.75, 0]
    expected = torch.tensor([[0.5, 0.5, 0.5], [0.75, 0.625, 0.375], [0.875, 0.6875, 0.5], [0.0, 0.5, 0.5]])
    torch.testing.assert_close(u, expected, atol=1e-6, rtol=0)
    u.sum().backward()
    assert torch.isfinite(p.grad).all()
    with pytest.raises(HashGridConfigError, match="aabb"):
        contract_to_unit_cube(p, torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0]]))


def test_make_mlp_torch():
    mlp = make_mlp(97, 256, 3, 512)
    linears = [m for m in mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(97, 256), (256, 256), (256, 256), (256, 512)]
    assert sum(p.numel() for p in mlp.parameters()) == 97 * 256 + 256 + 2 * (256 * 256 + 256) + 256 * 512 + 512
    assert mlp(torch.rand(2, 4, 97)).shape == (2, 4, 512)
    assert isinstance(make_mlp(8, 16, 0, 3), torch.nn.Sequential) and len(make_mlp(8, 16, 0, 3)) == 1
    if not tcnn_available():
        with pytest.warns(UserWarning, match="torch MLP"):
            make_mlp(8, 64, 2, 3, implementation="tcnn")


# ------------------------------------------------------------------------------------------------------------
# GPU only: against a transcription of tcnn's kernel_grid, compiled with tcnn's --use_fast_math
# ------------------------------------------------------------------------------------------------------------

# Transcribed from tiny-cuda-nn (BSD-3-Clause) include/tiny-cuda-nn/common_device.h (grid_scale,
# grid_resolution, pos_fract, grid_index, coherent_prime_hash) and encodings/grid.h (kernel_grid, Linear,
# Hash); T = float or __half, the accumulation `result = fma((T)weight, value, result)` as in tcnn.
TCNN_KERNEL_TRANSCRIPTION = r"""
#include <cuda_fp16.h>
__device__ unsigned int grid_index(unsigned int hashmap_size, unsigned int resolution, const unsigned int* p) {
    unsigned int stride = 1, index = 0;
    if (resolution <= 0x659u) {
        for (int d = 0; d < 3; ++d) { index += p[d] * stride; stride *= resolution; }
    } else { stride = 0xFFFFFFFFu; }
    if (hashmap_size < stride) { index = (p[0] * 1u) ^ (p[1] * 2654435761u) ^ (p[2] * 805459861u); }
    return index % hashmap_size;
}
template <typename T>
__device__ void grid_level(unsigned int n, unsigned int F, const unsigned int* offsets, unsigned int base_resolution,
        float log2_per_level_scale, const T* grid, const float* x, T* out, float* scales, unsigned int* resolutions) {
    unsigned int i = blockIdx.x * blockDim.x + threadIdx.x;
    unsigned int level = blockIdx.y, L = gridDim.y;
    if (i >= n) return;
    grid += offsets[level] * F;
    unsigned int hashmap_size = offsets[level + 1] - offsets[level];
    float scale = exp2f(level * log2_per_level_scale) * base_resolution - 1.0f;
    unsigned int resolution = (unsigned int)ceilf(scale) + 1;
    if (i == 0) { scales[level] = scale; resolutions[level] = resolution; }
    float pos[3]; unsigned int pos_grid[3];
    for (int d = 0; d < 3; ++d) {
        pos[d] = fmaf(scale, x[i * 3 + d], 0.5f);
        float tmp = floorf(pos[d]);
        pos_grid[d] = (unsigned int)(int)tmp;
        pos[d] -= tmp;
    }
    T result[8];
    for (unsigned int f = 0; f < F; ++f) result[f] = (T)0.0f;
    for (unsigned int idx = 0; idx < 8; ++idx) {
        float weight = 1; unsigned int local[3];
        for (int d = 0; d < 3; ++d) {
            if ((idx & (1u << d)) == 0) { weight *= 1 - pos[d]; local[d] = pos_grid[d]; }
            else { weight *= pos[d]; local[d] = pos_grid[d] + 1; }
        }
        unsigned int index = grid_index(hashmap_size, resolution, local) * F;
        for (unsigned int f = 0; f < F; ++f) result[f] = fma_t((T)weight, grid[index + f], result[f]);
    }
    for (unsigned int f = 0; f < F; ++f) out[i * L * F + level * F + f] = result[f];
}
"""
TCNN_KERNEL_WRAPPERS = r"""
__device__ float fma_t(float a, float b, float c) { return fmaf(a, b, c); }
__device__ __half fma_t(__half a, __half b, __half c) { return __hfma(a, b, c); }
"""


def _tcnn_transcription_module():
    cp = pytest.importorskip("cupy")
    source = TCNN_KERNEL_TRANSCRIPTION.replace("template <typename T>", TCNN_KERNEL_WRAPPERS + "template <typename T>")
    source += r"""
extern "C" __global__ void grid_f32(unsigned int n, unsigned int F, const unsigned int* o, unsigned int b, float s,
    const float* g, const float* x, float* out, float* sc, unsigned int* r) {
    grid_level<float>(n, F, o, b, s, g, x, out, sc, r);
}
extern "C" __global__ void grid_f16(unsigned int n, unsigned int F, const unsigned int* o, unsigned int b, float s,
    const __half* g, const float* x, __half* out, float* sc, unsigned int* r) {
    grid_level<__half>(n, F, o, b, s, g, x, out, sc, r);
}
"""
    return cp, cp.RawModule(code=source, options=("--use_fast_math", "-std=c++17"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize(
    "cfg",
    [
        CFG_DENSE_AND_HASHED,
        CFG_MOSTLY_HASHED,
        dict(num_levels=12, features_per_level=4, log2_hashmap_size=19, base_resolution=16, max_resolution=128),
        dict(num_levels=12, features_per_level=4, log2_hashmap_size=19, base_resolution=128, max_resolution=512),
        dict(num_levels=16, features_per_level=2, log2_hashmap_size=19, base_resolution=16, max_resolution=2048),
    ],
)
def test_reference_matches_tcnn_kernel_transcription_on_gpu(cfg):
    cp, module = _tcnn_transcription_module()
    torch.manual_seed(0)
    enc = HashGridEncoding(HashGridConfig(implementation="torch", **cfg)).cuda()
    with torch.no_grad():
        enc.params.uniform_(-1.0, 1.0)
    L, F = cfg["num_levels"], cfg["features_per_level"]
    x = torch.cat([torch.from_numpy(special_points()), torch.rand(200_000, 3)]).cuda()
    offsets = torch.tensor([lv.offset for lv in enc.levels] + [enc.n_params // F], dtype=torch.int32).cuda()
    log2_scale = np.float32(np.log2(np.float32(enc.config.resolved_per_level_scale())))
    n = x.shape[0]
    results = {}
    for name, dtype in (("grid_f32", torch.float32), ("grid_f16", torch.float16)):
        out = torch.empty(n, L * F, dtype=dtype, device="cuda")
        scales = torch.empty(L, dtype=torch.float32, device="cuda")
        resolutions = torch.empty(L, dtype=torch.int32, device="cuda")
        grid = enc.params.detach().to(dtype).contiguous()
        module.get_function(name)(
            ((n + 255) // 256, L),
            (256,),
            (
                np.uint32(n),
                np.uint32(F),
                offsets.data_ptr(),
                np.uint32(cfg["base_resolution"]),
                log2_scale,
                grid.data_ptr(),
                x.data_ptr(),
                out.data_ptr(),
                scales.data_ptr(),
                resolutions.data_ptr(),
            ),
        )
        torch.cuda.synchronize()
        results[name] = (out.float(), scales.cpu(), resolutions.cpu())
    with torch.no_grad():
        ours = enc(x)
    out32, scales, resolutions = results["grid_f32"]
    # The device's fast-math exp2f (ex2.approx, documented to 2 ulp) can differ from the host's float32 exp2 by an
    # ulp or two; tcnn itself sizes the tables on the host and evaluates scales on the device. The resolutions
    # (ceil) agree.
    ours_scales = torch.tensor([lv.scale for lv in enc.levels])
    ulp = (scales.view(torch.int32) - ours_scales.view(torch.int32)).abs().max().item()
    assert ulp <= 4
    assert resolutions.tolist() == [lv.resolution for lv in enc.levels]
    # With the device's scales substituted, everything else (vertices, weights, dense/hashed rows) must agree to
    # float32 rounding; with our own scales the difference is what an ulp of scale moves the fine levels by.
    device_levels = [dataclasses.replace(lv, scale=float(sc)) for lv, sc in zip(enc.levels, scales.tolist())]
    with torch.no_grad():
        ours_device_scales = hash_grid_reference(x, enc.params, device_levels, F)
        ours_half_tables = hash_grid_reference(x, enc.params.half().float(), device_levels, F)
    fp32_error = float((out32 - ours_device_scales).abs().max())
    scale_error = float((out32 - ours).abs().max())
    fp16_error = float((results["grid_f16"][0] - ours_half_tables).abs().max())
    print(
        f"\n{cfg}: scale ulp {ulp}; max |transcription - reference|: fp32 {fp32_error:.3g} (own scales "
        f"{scale_error:.3g}), fp16 {fp16_error:.3g}"
    )
    assert fp32_error < 2e-6
    assert scale_error < 1e-3
    assert fp16_error < 1e-2  # fp16 weights and fp16 accumulation of 8 weighted O(1) values
