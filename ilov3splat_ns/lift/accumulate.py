"""Per-Gaussian sums over the training views, from each Gaussian's blending weight per SAM mask (docs/lifting.md).

For view v, Gaussian i and mask m of that view, the vote is `votes[i, m] = sum_p w_i(p) [mask(p) = m]`, w_i(p) the
Gaussian's blending weight at pixel p (`Ilov3SplatModel.blending_weight_sums`), and `total[i] = sum_p w_i(p)`. From
them, summed over the views:

    mask part       M_i = sum_v votes_v[i] @ clip_v / T_i          (clip_v [K_v, D]: the masks' CLIP embeddings)
    tile part       P_i(s) = sum_v total_v[i] tile_v,s(uv_v,i) / T_i (the pyramid's tile embedding at the Gaussian's
                                                                      projected mean; tiles are >= 5 % of the image)
    masked fraction f_i = sum_v sum_m votes_v[i, m] / T_i,  T_i = sum_v total_v[i]

and the lifted code is (w M_i, (1 - w f_i) P_i(s) for each scale s): the blending-weighted mean of the per-pixel
hybrid target normalize(w m + (1 - w) t) of `data/targets.py` (w on masked pixels, tile alone elsewhere), which
`fields/lifted_language.py` decodes at any scale. Everything is kept in a k-dimensional orthonormal basis of the
scene's embeddings (`scene_basis`), so memory is N (1 + S) k floats whatever the number of views.

Each Gaussian's majority mask per view (votes / total >= `assign_fraction`) and the Gaussians each view sees are kept
as sparse lists for the instance association (`lift/instances.py`).
"""

from __future__ import annotations

from typing import Dict, Iterable, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.data.targets import nearest_indices, pixel_centers_uv, pyramid_tile_embedding
from ilov3splat_ns.formats.cache_record import ViewCache

VISIBLE_WEIGHT = 1e-3
"""A Gaussian counts as seen by a view when its blending weights there sum to at least this (pixels' worth)."""


def scene_basis(views: Iterable[ViewCache], rank: int, tiles_per_view: int = 1024, seed: int = 0) -> Tensor:
    """[k, D] orthonormal basis (k <= rank) of the scene's CLIP embeddings: the leading eigenvectors of the second
    moment of the masks' embeddings and of up to `tiles_per_view` random pyramid tiles of every view (streamed: one
    [D, D] sum); directions whose singular value is below 1e-2 of the largest are left out, so a cache whose
    embeddings span few directions (the oracle's categories) gets a small k."""
    generator = np.random.default_rng(seed)
    moment: Optional[np.ndarray] = None
    for view in views:
        rows = np.asarray(view.clip, dtype=np.float64)
        if view.pyramid is not None:
            flat = np.asarray(view.pyramid).reshape(-1, view.clip_dim)
            pick = generator.choice(flat.shape[0], min(tiles_per_view, flat.shape[0]), replace=False)
            tiles = flat[np.sort(pick)].astype(np.float64)
            rows = np.concatenate([rows, tiles[np.linalg.norm(tiles, axis=1) > 0.5]])
        moment = rows.T @ rows if moment is None else moment + rows.T @ rows
    if moment is None:
        raise ValueError("scene_basis needs at least one view")
    values, vectors = np.linalg.eigh(moment)  # ascending
    singular = np.sqrt(np.clip(values[::-1], 0, None))
    keep = int((singular > 1e-2 * singular[0]).sum()) if singular[0] > 0 else 1
    return torch.from_numpy(vectors[:, ::-1][:, : max(1, min(rank, keep))].T.copy()).float()


def view_mask_pixels(view: ViewCache, height: int, width: int) -> Tensor:
    """[H, W] int64 mask id of each pixel of an H x W render (nearest cache cell, as the training targets), -1 none."""
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    uv = pixel_centers_uv(rows.reshape(-1), cols.reshape(-1), height, width)
    masks = torch.from_numpy(np.array(view.masks, dtype=np.int64))  # a copy: the cache file is read-only
    ids = masks[nearest_indices(uv[:, 1], masks.shape[0]), nearest_indices(uv[:, 0], masks.shape[1])]
    return ids.long().reshape(height, width)


def mask_indicators(mask_pixels: Tensor, num_masks: int) -> Tensor:
    """[H, W, K + 1] float32: one channel per mask (1 where the pixel is in it) and a last channel of ones (the total)."""
    height, width = mask_pixels.shape
    out = torch.zeros(height * width, num_masks + 1)
    flat = mask_pixels.reshape(-1)
    inside = (flat >= 0).nonzero().squeeze(1)
    out[inside, flat[inside]] = 1.0
    out[:, num_masks] = 1.0
    return out.reshape(height, width, num_masks + 1)


class LiftAccumulator:
    """Running sums of the lift over views (see the module docstring), on the device of `basis`.

    Args:
        num_gaussians: N.
        basis: [k, D] orthonormal rows the embeddings are kept in.
        pyramid_scales: [S] the cache's pyramid scales (empty: no pyramid).
        assign_fraction: a Gaussian's majority mask in a view needs votes / total at least this.
    """

    def __init__(self, num_gaussians: int, basis: Tensor, pyramid_scales: Sequence[float],
                 assign_fraction: float = 0.5) -> None:  # fmt: skip
        device = basis.device
        self.basis = basis
        self.pyramid_scales = tuple(float(s) for s in pyramid_scales)
        self.assign_fraction = float(assign_fraction)
        k, num_scales = basis.shape[0], len(self.pyramid_scales)
        self.total = torch.zeros(num_gaussians, device=device)
        self.masked = torch.zeros(num_gaussians, device=device)
        self.mask_sum = torch.zeros(num_gaussians, k, device=device)
        self.tile_sum = torch.zeros(num_gaussians, num_scales, k, device=device)
        self.assignments: List[np.ndarray] = []  # per view: [a, 3] (gaussian, global mask id, weight) float64
        self.visible: List[np.ndarray] = []  # per view: int32 ids of the Gaussians it sees
        self.mask_view: List[int] = []  # global mask id -> view index
        self.done: List[str] = []  # view stems accumulated, in order

    @property
    def num_masks(self) -> int:
        return len(self.mask_view)

    def add_view(self, stem: str, sums: Tensor, means2d: Tensor, radii: Tensor, view: ViewCache, height: int,
                 width: int) -> None:  # fmt: skip
        """Add one view: `sums` [N, K + 1] the blending-weight sums of its mask indicators (`mask_indicators`),
        `means2d` [N, 2] projected means in pixels, `radii` [N] (0: culled) of an H x W render."""
        device = self.basis.device
        num_masks = view.num_masks
        sums = sums.to(device)
        votes, total = sums[:, :num_masks], sums[:, num_masks]
        self.total += total
        self.masked += votes.sum(1)
        if num_masks:
            clip = torch.from_numpy(np.asarray(view.clip, dtype=np.float32)).to(device)
            self.mask_sum += votes @ (clip @ self.basis.T)
        seen = ((total >= VISIBLE_WEIGHT) & (radii.to(device) > 0)).nonzero().squeeze(1)
        if view.pyramid is not None and self.pyramid_scales and seen.numel():
            pyramid = torch.from_numpy(np.asarray(view.pyramid, dtype=np.float32)).to(device) @ self.basis.T
            uv = (means2d.to(device)[seen] / torch.tensor([width, height], device=device)).clamp(0, 1)
            scales = torch.tensor(self.pyramid_scales, device=device)
            for s, scale in enumerate(self.pyramid_scales):
                at = torch.full((seen.numel(),), scale, device=device)
                tile = pyramid_tile_embedding(pyramid, scales, uv, at)  # [n, k], zeros where no tile
                self.tile_sum[seen, s] += total[seen, None] * tile
        offset = self.num_masks
        self.mask_view.extend([len(self.done)] * num_masks)
        if num_masks:
            best_votes, best = votes.max(dim=1)
            assigned = ((best_votes >= self.assign_fraction * total) & (total >= VISIBLE_WEIGHT)).nonzero().squeeze(1)
            self.assignments.append(np.stack([assigned.cpu().double().numpy(),
                                              (best[assigned] + offset).cpu().double().numpy(),
                                              best_votes[assigned].cpu().double().numpy()], axis=1))  # fmt: skip
        else:
            self.assignments.append(np.zeros((0, 3)))
        self.visible.append(seen.cpu().numpy().astype(np.int32))
        self.done.append(stem)

    def codes(self, mask_weight: float) -> Tensor:
        """[N, (1 + S) k] the lifted language codes (`fields/lifted_language.py`); zeros for unseen Gaussians."""
        total = self.total.clamp_min(1e-12)[:, None]
        fraction = (self.masked / self.total.clamp_min(1e-12)).clamp(0, 1)
        mask_part = mask_weight * self.mask_sum / total
        tile_part = (1 - mask_weight * fraction)[:, None, None] * self.tile_sum / total[:, :, None]
        return torch.cat([mask_part, tile_part.flatten(1)], dim=1)

    # ---- resuming

    def state(self) -> Dict[str, np.ndarray]:
        """Plain arrays of everything accumulated (numpy, no pickle), for `from_state`."""
        lengths = np.array([len(a) for a in self.assignments], np.int64)
        visible_lengths = np.array([len(v) for v in self.visible], np.int64)
        return {
            "basis": self.basis.cpu().numpy(), "pyramid_scales": np.array(self.pyramid_scales, np.float64),
            "assign_fraction": np.array(self.assign_fraction), "total": self.total.cpu().numpy(),
            "masked": self.masked.cpu().numpy(), "mask_sum": self.mask_sum.cpu().numpy(),
            "tile_sum": self.tile_sum.cpu().numpy(),
            "assignments": np.concatenate(self.assignments) if self.assignments else np.zeros((0, 3)),
            "assignment_lengths": lengths,
            "visible": np.concatenate(self.visible) if self.visible else np.zeros(0, np.int32),
            "visible_lengths": visible_lengths, "mask_view": np.array(self.mask_view, np.int64),
            "done": np.array(self.done, dtype=np.str_),
        }  # fmt: skip

    @classmethod
    def from_state(cls, state: Dict[str, np.ndarray], device: Optional[torch.device] = None) -> "LiftAccumulator":
        basis = torch.from_numpy(state["basis"]).to(device or "cpu")
        out = cls(
            int(state["total"].shape[0]), basis, state["pyramid_scales"].tolist(), float(state["assign_fraction"])
        )
        for name in ("total", "masked", "mask_sum", "tile_sum"):
            setattr(out, name, torch.from_numpy(state[name]).to(basis.device))
        out.assignments = np.split(state["assignments"], np.cumsum(state["assignment_lengths"])[:-1])
        out.visible = np.split(state["visible"], np.cumsum(state["visible_lengths"])[:-1])
        if not len(state["assignment_lengths"]):
            out.assignments, out.visible = [], []
        out.mask_view = state["mask_view"].tolist()
        out.done = [str(s) for s in state["done"]]
        return out
