"""Exhaustive k-nearest field centres in torch, on the points' device (issue 17).

A map holds hundreds to thousands of fields, so an exhaustive search is a few matrix products on
a GPU and, unlike a kd-tree on the host, never reads anything back: every shape is known from
the number of points and fields. Points are searched in blocks so that each ``[n, F]``
distance matrix stays bounded.
"""

from __future__ import annotations

import torch
from torch import Tensor

MAX_DISTANCE_ELEMENTS = 1 << 22
"""Bound of points x fields of one distance block (16 MiB of float32)."""


def knn_brute(
    p_W: Tensor, centers_W: Tensor, ids: Tensor, k: int, max_distance_m: float
) -> tuple[Tensor, Tensor]:
    """The k nearest centres of every point.

    Args:
        p_W: float32 ``[N, 3]`` points.
        centers_W: float32 ``[F, 3]`` centres, on the points' device.
        ids: int64 ``[F]`` id of each centre.
        k: Neighbours per point.
        max_distance_m: Centres this far or farther are missing.

    Returns:
        ``ids int64 [N, k]`` sorted by distance (-1 where missing) and ``dist_m float32
        [N, k]`` (+inf where missing).
    """
    n, f = p_W.shape[0], centers_W.shape[0]
    kk = min(k, f)
    if kk == 0 or n == 0:
        return p_W.new_full((n, k), -1, dtype=torch.long), p_W.new_full((n, k), torch.inf)
    step = max(1, MAX_DISTANCE_ELEMENTS // f)
    parts = [_block(p_W[s : s + step], centers_W, kk) for s in range(0, n, step)]
    rows = parts[0][0] if len(parts) == 1 else torch.cat([r for r, _ in parts])
    dist = parts[0][1] if len(parts) == 1 else torch.cat([d for _, d in parts])
    missing = ~(dist < max_distance_m)  # NaN points too
    out_ids = torch.where(missing, torch.full_like(rows, -1), ids[rows])
    dist = torch.where(missing, torch.full_like(dist, torch.inf), dist)
    if kk < k:  # fewer fields than neighbours asked for
        out_ids = torch.cat([out_ids, out_ids.new_full((n, k - kk), -1)], dim=1)
        dist = torch.cat([dist, dist.new_full((n, k - kk), torch.inf)], dim=1)
    return out_ids, dist


def _block(p: Tensor, centers: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Rows and exact distances of the k nearest centres of a block of points.

    The matrix-product distances choose the neighbours (fast, but they lose digits to
    cancellation far from the origin); the chosen ones are measured again by differences.
    """
    rows = torch.topk(torch.cdist(p, centers), k, dim=1, largest=False, sorted=True).indices
    dist = (p[:, None, :] - centers[rows]).norm(dim=-1)
    # the re-measured distances may swap near-ties: keep each row sorted
    dist, order = torch.sort(dist, dim=1)
    return rows.gather(1, order), dist
