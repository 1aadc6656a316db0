"""The world frame of the input data: undoing nerfstudio's dataparser transform on points and on whole Gaussians.

nerfstudio trains in a normalised frame, x_train = s · (R x_world + t) (dataparser_transforms.json: `transform` =
[R | t], `scale` = s). The map is written in the world frame of transforms.json, so a robot's poses apply directly:
positions go through the inverse, Gaussians too (log-scales shift by −log s, orientations rotate by Rᵀ, and the
view-dependent colour's SH coefficients rotate with the frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict

import numpy as np
import torch

from ilov3splat_ns.errors import Ilov3SplatError


class FrameError(Ilov3SplatError):
    """The dataparser transform cannot be undone (not a rotation, a non-positive scale)."""


@dataclass(frozen=True)
class SceneFrame:
    """x_train = scale · (rotation @ x_world + translation)."""

    rotation: np.ndarray
    """[3, 3] float64 rotation (orthonormalised, det +1)."""
    translation: np.ndarray
    """[3] float64."""
    scale: float
    """s > 0."""

    @classmethod
    def from_dataparser(cls, transform: np.ndarray, scale: float) -> "SceneFrame":
        """From nerfstudio's dataparser_transform [3, 4] and dataparser_scale."""
        transform = np.asarray(transform, dtype=np.float64)
        if transform.shape != (3, 4) or not np.isfinite(transform).all() or not (scale > 0 and math.isfinite(scale)):
            raise FrameError(f"dataparser transform {transform.shape} with scale {scale}: need a finite [3, 4] "
                             f"[R | t] and a positive scale")  # fmt: skip
        u, _, vt = np.linalg.svd(transform[:, :3])  # float32 round-off: the nearest rotation
        rotation = u @ vt
        if np.linalg.det(rotation) < 0:
            raise FrameError("the dataparser transform mirrors the scene; Gaussians cannot be exported in its world "
                             "frame")  # fmt: skip
        return cls(rotation, transform[:, 3].copy(), float(scale))

    def to_json(self) -> Dict[str, Any]:
        return {
            "name": "world frame of the input data (transforms.json)",
            "dataparser_transform": np.hstack([self.rotation, self.translation[:, None]]).round(9).tolist(),
            "dataparser_scale": self.scale,
            "training_from_world": "x_train = dataparser_scale * (R @ x_world + t), [R | t] = dataparser_transform",
        }

    def points_to_world(self, points: np.ndarray) -> np.ndarray:
        """[N, 3] training-frame points -> world frame (float64)."""
        return (np.asarray(points, dtype=np.float64) / self.scale - self.translation) @ self.rotation

    def gaussians_to_world(self, params: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """3DGS parameters (means, log-scales, wxyz quats, opacity logits, features_dc, features_rest [N, K, 3]) of
        the training frame -> the same Gaussians, rendering the same, in the world frame."""
        to_world = self.rotation.T  # world <- training rotation
        out = dict(params)
        means = params["means"].double().numpy()
        out["means"] = torch.from_numpy(self.points_to_world(means)).float()
        out["scales"] = params["scales"] - math.log(self.scale)
        out["quats"] = torch.from_numpy(quat_multiply(rotation_to_quat(to_world), params["quats"].double().numpy()))
        out["quats"] = out["quats"].float()
        rest = params.get("features_rest")
        if rest is not None and rest.shape[1] > 0:
            degree = int(round(math.sqrt(rest.shape[1] + 1))) - 1
            rotate = torch.from_numpy(sh_rotation(to_world, degree)[1:, 1:]).to(rest)
            out["features_rest"] = torch.einsum("ab,nbc->nac", rotate, rest)
        return out


def rotation_to_quat(rotation: np.ndarray) -> np.ndarray:
    """[4] wxyz unit quaternion of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return np.array([w, x, y, z])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of wxyz quaternions ([4] with [N, 4]): the rotation b, then a."""
    w1, x1, y1, z1 = np.moveaxis(np.broadcast_to(a, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)  # fmt: skip


def sh_rotation(rotation: np.ndarray, degree: int) -> np.ndarray:
    """[(degree+1)², (degree+1)²] matrix X taking SH coefficients c (gsplat's basis) of a colour f(d) to those of
    f(Rᵀ d), i.e. of the same colour in a frame rotated by R: Σ (X c)ᵢ Yᵢ(R d) = Σ cᵢ Yᵢ(d).

    Each band is rotation invariant, so X solves Y(R d) X' = Y(d) exactly on enough directions (least squares over
    256 fixed ones; block diagonal up to round-off).
    """
    from ilov3splat_ns.kernels.reference_rasterizer import _sh_bases

    dirs = np.random.default_rng(0).standard_normal((256, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    bases = _sh_bases(degree, torch.from_numpy(dirs)).numpy()  # Y(d)  [M, n]
    rotated = _sh_bases(degree, torch.from_numpy(dirs @ np.asarray(rotation, np.float64).T)).numpy()  # Y(R d)
    # f_new(R d) = f_old(d): Y(R d) c_new = Y(d) c_old for every d -> c_new = lstsq(Y(R d), Y(d)) c_old.
    matrix = np.linalg.lstsq(rotated, bases, rcond=None)[0]
    return matrix
