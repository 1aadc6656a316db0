"""Writing query results: Gaussians as a standard 3DGS PLY, binary masks as PNG, per-instance colours.

The PLY layout is the one of the original 3DGS code and nerfstudio's ``ns-export gaussian-splat``
(``ExportGaussianSplat``), which common splat viewers load: binary little-endian float32 properties
x, y, z, nx, ny, nz, f_dc_0..2, f_rest_0..3K-1, opacity, scale_0..2, rot_0..3, with
- scales as log-scales, opacity as a logit, rot as a wxyz quaternion (not necessarily normalised), i.e. the raw
  splatfacto parameters;
- f_rest channel-major: all K higher-order coefficients of red, then of green, then of blue (nerfstudio stores
  shs_rest as [N, K, 3] and exports ``shs_rest.transpose(1, 2).reshape(N, -1)``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Union

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.utils.io import atomic_open

ArrayLike = Union[Tensor, np.ndarray]
PathLike = Union[str, Path]

NOISE_GREY = (0.5, 0.5, 0.5)
"""Colour of noise Gaussians (label -1) in :func:`instance_colors`."""


class ExportInputError(Ilov3SplatError):
    """An export function received arrays of the wrong shape or a file it cannot read."""


def _np(name: str, array: ArrayLike) -> np.ndarray:
    if isinstance(array, Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise ExportInputError(f"`{name}` must be a torch.Tensor or numpy.ndarray, got {type(array).__name__}.")
    return np.asarray(array, dtype=np.float32)


def _check_shape(name: str, array: np.ndarray, shape: tuple) -> None:
    if array.shape != shape:
        raise ExportInputError(f"`{name}` must have shape {shape}, got {array.shape}.")


def ply_property_names(num_rest_coeffs: int) -> list:
    """Vertex property names, in file order, for K = ``num_rest_coeffs`` higher-order SH coefficients per channel."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * num_rest_coeffs)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


NS_EXPORT_MIN_OPACITY_LOGIT = -5.5373
"""logit(1/255): `ns-export gaussian-splat` leaves out Gaussians below this opacity (rasterizers skip them)."""


def ns_export_rows(params: Dict[str, Optional[ArrayLike]]) -> np.ndarray:
    """bool [N]: the Gaussians `ns-export gaussian-splat` writes of these parameters (PLY names or
    `TrainedRun.splat_parameters` names: any [N, ...] arrays, opacities as logits): every value finite and the
    opacity at least 1/255."""
    arrays = {name: _np(name, value) for name, value in params.items() if value is not None}
    count = arrays["opacities"].shape[0]
    keep = np.ones(count, dtype=bool)
    for value in arrays.values():
        keep &= np.isfinite(value.reshape(count, -1)).all(axis=1)
    return keep & ~(arrays["opacities"].reshape(count) < NS_EXPORT_MIN_OPACITY_LOGIT)


def write_gaussians_ply(
    path: PathLike,
    means: ArrayLike,
    scales: ArrayLike,
    quats: ArrayLike,
    opacities: ArrayLike,
    sh_dc: ArrayLike,
    sh_rest: Optional[ArrayLike] = None,
) -> int:
    """Write Gaussians as a standard 3DGS PLY (see the module docstring), atomically.

    Args:
        path: output .ply.
        means: [N, 3] positions.
        scales: [N, 3] log-scales.
        quats: [N, 4] quaternions, wxyz.
        opacities: [N] or [N, 1] opacity logits.
        sh_dc: [N, 3] (or [N, 1, 3]) degree-0 SH coefficients.
        sh_rest: [N, K, 3] higher-order SH coefficients (K = (degree + 1)² − 1), or None for K = 0.

    Returns:
        N, the number of Gaussians written.
    """
    means_np = _np("means", means)
    if means_np.ndim != 2 or means_np.shape[1] != 3:
        raise ExportInputError(f"`means` must be [N, 3], got {means_np.shape}.")
    n = means_np.shape[0]
    scales_np = _np("scales", scales)
    _check_shape("scales", scales_np, (n, 3))
    quats_np = _np("quats", quats)
    _check_shape("quats", quats_np, (n, 4))
    opacities_np = _np("opacities", opacities)
    if opacities_np.shape not in ((n,), (n, 1)):
        raise ExportInputError(f"`opacities` must be [N] or [N, 1] with N={n}, got {opacities_np.shape}.")
    opacities_np = opacities_np.reshape(n)
    sh_dc_np = _np("sh_dc", sh_dc)
    if sh_dc_np.shape == (n, 1, 3):
        sh_dc_np = sh_dc_np.reshape(n, 3)
    _check_shape("sh_dc", sh_dc_np, (n, 3))
    if sh_rest is None:
        rest_np = np.zeros((n, 0), np.float32)
        num_rest = 0
    else:
        sh_rest_np = _np("sh_rest", sh_rest)
        if sh_rest_np.ndim != 3 or sh_rest_np.shape[0] != n or sh_rest_np.shape[2] != 3:
            raise ExportInputError(f"`sh_rest` must be [N, K, 3] with N={n}, got {sh_rest_np.shape}.")
        num_rest = sh_rest_np.shape[1]
        rest_np = sh_rest_np.transpose(0, 2, 1).reshape(n, 3 * num_rest)  # channel-major, as ns-export

    columns = np.concatenate(
        [means_np, np.zeros((n, 3), np.float32), sh_dc_np, rest_np, opacities_np[:, None], scales_np, quats_np],
        axis=1,
    )
    if not np.isfinite(columns).all():
        bad = int((~np.isfinite(columns).all(axis=1)).sum())
        raise ExportInputError(
            f"{bad} Gaussians have NaN/Inf parameters; drop them before writing "
            f"{path} (keep = isfinite(params).all(-1))."
        )
    names = ply_property_names(num_rest)
    header = ["ply", "format binary_little_endian 1.0", "comment Generated by ilov3splat-ns", f"element vertex {n}"]
    header += [f"property float {name}" for name in names]
    header.append("end_header")
    header_bytes = ("\n".join(header) + "\n").encode("ascii")

    # Streamed, not joined into one bytes object: a 1M-Gaussian SH-3 scene is ~250 MB.
    with atomic_open(path) as f:
        f.write(header_bytes)
        f.write(np.ascontiguousarray(columns, dtype="<f4").tobytes())
    return n


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def read_gaussians_ply(path: PathLike) -> Dict[str, np.ndarray]:
    """Read a binary little-endian 3DGS PLY (e.g. from :func:`write_gaussians_ply` or ns-export).

    Returns:
        dict with ``means`` [N,3], ``scales`` [N,3] (log), ``quats`` [N,4] (wxyz), ``opacities`` [N] (logit),
        ``sh_dc`` [N,3], ``sh_rest`` [N,K,3] (K = 0 when absent), and ``properties``, the vertex property names in
        file order (as an object array).
    """
    path = Path(path)
    where = f"{path}"
    if not path.is_file():
        raise FileNotFoundError(f"{where}: no such file; check the path.")
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ExportInputError(f"{where}: not a PLY file (first line is not 'ply').")
        count = None
        fields = []
        while True:
            line = f.readline()
            if not line:
                raise ExportInputError(f"{where}: header has no end_header line.")
            words = line.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format" and words[1] != "binary_little_endian":
                raise ExportInputError(f"{where}: format {words[1]} unsupported; only binary_little_endian.")
            if words[0] == "element":
                if words[1] != "vertex" or count is not None:
                    raise ExportInputError(f"{where}: element {words[1]} unsupported; a 3DGS PLY has only vertices.")
                count = int(words[2])
            if words[0] == "property":
                if words[1] == "list" or words[1] not in _PLY_TYPES:
                    raise ExportInputError(f"{where}: vertex property {' '.join(words[1:])} unsupported.")
                fields.append((words[2], "<" + _PLY_TYPES[words[1]]))
        if count is None:
            raise ExportInputError(f"{where}: no vertex element in the header.")
        dtype = np.dtype(fields)
        body = f.read(count * dtype.itemsize)
        if len(body) != count * dtype.itemsize:
            raise ExportInputError(f"{where}: file truncated ({len(body)} of {count * dtype.itemsize} data bytes).")
        data = np.frombuffer(body, dtype=dtype, count=count)
    names = [name for name, _ in fields]
    missing = [name for name in ply_property_names(0) if name not in names and name not in ("nx", "ny", "nz")]
    if missing:
        raise ExportInputError(f"{where}: not a 3DGS PLY, missing properties {missing}.")

    def stack(keys):
        return np.stack([data[key].astype(np.float32) for key in keys], axis=1)

    num_rest = sum(1 for name in names if name.startswith("f_rest_"))
    if num_rest % 3:
        raise ExportInputError(f"{where}: {num_rest} f_rest properties, not a multiple of 3.")
    k = num_rest // 3
    rest = stack([f"f_rest_{i}" for i in range(num_rest)]) if num_rest else np.zeros((count, 0), np.float32)
    return {
        "means": stack(["x", "y", "z"]),
        "scales": stack(["scale_0", "scale_1", "scale_2"]),
        "quats": stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
        "opacities": data["opacity"].astype(np.float32),
        "sh_dc": stack(["f_dc_0", "f_dc_1", "f_dc_2"]),
        "sh_rest": rest.reshape(count, 3, k).transpose(0, 2, 1).copy(),
        "properties": np.array(names, dtype=object),
    }


def write_mask_png(path: PathLike, mask: ArrayLike) -> None:
    """Write a bool [H, W] mask as an 8-bit greyscale PNG (0 / 255), atomically."""
    from PIL import Image

    if isinstance(mask, Tensor):
        mask = mask.detach().cpu().numpy()
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ExportInputError(f"`mask` must be [H, W], got {mask.shape}.")
    with atomic_open(path) as f:
        Image.fromarray((mask.astype(bool).astype(np.uint8) * 255), mode="L").save(f, format="PNG")


def instance_colors(labels: ArrayLike) -> ArrayLike:
    """Distinct, deterministic RGB colours in [0, 1] per Gaussian from its instance label.

    Hue steps by the golden ratio per label id (neighbouring ids get far-apart hues); saturation and value cycle
    over three levels so that ids whose hues come close again still differ. Noise (-1) is grey.

    Args:
        labels: [N] int labels (torch or numpy).

    Returns:
        [N, 3] float32, same array type (and device) as ``labels``.
    """
    is_tensor = isinstance(labels, Tensor)
    lab = labels.detach().cpu().numpy() if is_tensor else np.asarray(labels)
    lab = lab.astype(np.int64).reshape(-1)
    ids = np.maximum(lab, 0).astype(np.float64)
    hue = np.mod(ids * 0.6180339887498949, 1.0)
    saturation = np.array([0.75, 0.55, 0.95])[lab.clip(min=0) % 3]
    value = np.array([0.95, 0.75, 0.85])[(lab.clip(min=0) // 3) % 3]
    # HSV → RGB (vectorised form of colorsys.hsv_to_rgb).
    h6 = hue * 6.0
    sector = np.floor(h6).astype(np.int64) % 6
    frac = h6 - np.floor(h6)
    p = value * (1.0 - saturation)
    q = value * (1.0 - saturation * frac)
    t = value * (1.0 - saturation * (1.0 - frac))
    table = np.stack(
        [
            np.stack([value, t, p], 1),
            np.stack([q, value, p], 1),
            np.stack([p, value, t], 1),
            np.stack([p, q, value], 1),
            np.stack([t, p, value], 1),
            np.stack([value, p, q], 1),
        ],
        axis=0,
    )
    rgb = table[sector, np.arange(lab.shape[0])].astype(np.float32)
    rgb[lab < 0] = NOISE_GREY
    if is_tensor:
        return torch.from_numpy(rgb).to(labels.device)
    return rgb
