"""Mesh blocks found from the fields' priors: only blocks the fused surface passes through.

Without a prior every block that meets a field sphere is a candidate (most hold free space);
with it, the grid points near the fused surface are known, so the candidates are the blocks
within one grid spacing of them: about a quarter of the sphere blocks in an apartment.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ngm_service.map.prior import TSDF_SCALE
from ngm_service.queries import mesh_blocks as mb

NEAR_S = 0.35
"""|s| of the grid points kept as surface evidence: a surface point is at most half a grid
diagonal (0.87 spacing) from a grid point, under 0.35 tau at the defaults."""


def prior_surface_blocks(
    bank: Any, grid: mb.Grid, field_ids: torch.Tensor, bounds: np.ndarray | None
) -> np.ndarray:
    """int64 ``[m, 3]`` blocks (sorted, unique) within one prior spacing of an observed grid
    point with ``|s| < NEAR_S`` of fields ``field_ids``.

    Args:
        bank: A field bank with ``prior``.
        grid: The mesh lattices.
        field_ids: Fields to mesh.
        bounds: Optional [2, 3] (min, max) world box the blocks must meet.
    """
    prior = bank.prior
    ids = field_ids.to(prior.device).long()
    if ids.numel() == 0:
        return np.empty((0, 3), np.int64)
    limit = int(NEAR_S * TSDF_SCALE)
    near = (prior.weight[ids] > 0) & (prior.tsdf[ids].abs() < limit)  # [F, n^3]
    row, flat = torch.nonzero(near, as_tuple=True)
    if row.numel() == 0:
        return np.empty((0, 3), np.int64)
    n = prior.n
    ijk = torch.stack([flat // (n * n), (flat // n) % n, flat % n], dim=1).double()
    p_F = ijk * prior.spacing_m - prior.radius_m
    T = bank.T_W_F[ids].double()[row]  # [P, 4, 4]
    p_W = (torch.einsum("pij,pj->pi", T[:, :3, :3], p_F) + T[:, :3, 3]).cpu().numpy()
    d = prior.spacing_m
    corners = np.array([[a, b, c] for a in (-d, d) for b in (-d, d) for c in (-d, d)])
    keys = np.floor((p_W[:, None, :] + corners[None]) / grid.block_m).astype(np.int64)
    keys = keys.reshape(-1, 3)
    lo = keys.min(0)
    extent = keys.max(0) - lo + 1
    occupied = np.zeros(int(np.prod(extent)), bool)
    occupied[mb.encode(keys, lo, extent)] = True
    blocks = np.stack(np.unravel_index(np.flatnonzero(occupied), tuple(extent)), 1) + lo
    if bounds is not None:
        box_lo, box_hi = blocks * grid.block_m, (blocks + 1) * grid.block_m
        blocks = blocks[np.all(box_hi >= bounds[0], 1) & np.all(box_lo <= bounds[1], 1)]
    return blocks.astype(np.int64)
