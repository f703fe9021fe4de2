"""Grid-based field instantiation at a new keyframe (paper §3.2).

Points farther than r from every field centre are uncovered; on a grid of cell size
g = 2r/sqrt(3) (the cube inscribed in a field's sphere), randomly shifted per keyframe, one field
is created at the centre ``(idx + 0.5) g - shift`` of every cell that holds uncovered points and no
field centre. (The research code's centre ``(idx - shift + 0.5) g`` is off by ``shift (g - 1)``.)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from ngm_service.map.anchoring import Anchors
from ngm_service.map.field_bank import FieldBank

_GROUP = 64
"""Consecutive points tested together first (raster order keeps them close)."""
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def uncovered_mask(points_W: np.ndarray, centers_W: np.ndarray, radius_m: float) -> np.ndarray:
    """``[P]`` bool: no centre lies within ``radius_m`` of the point (exact).

    A keyframe has ~300k points and all but a few are covered once its area is mapped, so
    runs of ``_GROUP`` consecutive points are decided together where their bounding sphere lies
    wholly inside (or wholly outside) the nearest field; only the runs that straddle a field
    boundary are tested point by point (5-10x fewer kd-tree queries).
    """
    n = points_W.shape[0]
    if centers_W.shape[0] == 0:
        return np.ones(n, bool)
    from scipy.spatial import cKDTree

    tree = cKDTree(centers_W)
    whole = n // _GROUP * _GROUP  # the tail run (< _GROUP points) is tested point by point
    runs = points_W[:whole].reshape(-1, _GROUP, 3)
    centre = runs.mean(axis=1)
    # 1 mm of slack absorbs rounding: a run near the boundary is tested point by point
    spread = np.sqrt(np.square(runs - centre[:, None]).sum(axis=2).max(axis=1)) + 1e-3
    dist, _ = tree.query(centre, k=1)
    inside, outside = dist + spread <= radius_m, dist - spread > radius_m
    mask = np.ones(n, bool)
    mask[:whole] = np.repeat(outside, _GROUP)
    unsure = np.ones(n, bool)
    unsure[:whole] = ~np.repeat(inside | outside, _GROUP)
    if unsure.any():
        d_pt, _ = tree.query(points_W[unsure], k=1, distance_upper_bound=radius_m)
        mask[unsure] = ~(d_pt <= radius_m)
    return mask


def grid_cells(points_W: np.ndarray, cell_m: float, shift_m: np.ndarray) -> np.ndarray:
    """``[P, 3]`` int64 indices of the shifted grid cells holding the points."""
    return np.floor((points_W + shift_m) / cell_m).astype(np.int64)


def new_field_centers(
    points_W: np.ndarray, centers_W: np.ndarray, radius_m: float, shift_m: np.ndarray
) -> np.ndarray:
    """Centres of the fields to create for ``points_W`` given existing ``centers_W``.

    Args:
        points_W: ``[P, 3]`` back-projected points of the keyframe.
        centers_W: ``[F, 3]`` centres of the existing fields.
        radius_m: Field radius r.
        shift_m: ``[3]`` grid shift in ``[0, g)``.

    Returns:
        ``[n, 3]`` float64 centres, one per uncovered cell without a field centre.
    """
    g = 2.0 * radius_m / math.sqrt(3.0)
    unc = points_W[uncovered_mask(points_W, centers_W, radius_m)]
    if unc.shape[0] == 0:
        return np.zeros((0, 3))
    cells = _unique_cells(grid_cells(unc, g, shift_m))
    if centers_W.shape[0]:
        occupied = _unique_cells(grid_cells(centers_W, g, shift_m))
        keep = ~_rows_in(cells, occupied)
        cells = cells[keep]
    return (cells + 0.5) * g - shift_m


def _unique_cells(cells: np.ndarray) -> np.ndarray:
    """Distinct rows of int64 ``[P, 3]`` cell indices (|index| < 2^20: a 1-D key sort, ~5x
    faster than ``np.unique(axis=0)``)."""
    if cells.shape[0] == 0 or np.abs(cells).max() >= _KEY_OFFSET:
        return np.unique(cells, axis=0)
    c = cells + _KEY_OFFSET
    key = (c[:, 0] << (2 * _KEY_BITS)) | (c[:, 1] << _KEY_BITS) | c[:, 2]
    u = np.unique(key)
    mask = (1 << _KEY_BITS) - 1
    out = np.stack([u >> (2 * _KEY_BITS), (u >> _KEY_BITS) & mask, u & mask], axis=1)
    return out - _KEY_OFFSET


def _rows_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[len(a)]`` bool: row of ``a`` occurs in ``b`` (int64 rows of 3)."""
    dt = np.dtype((np.void, a.dtype.itemsize * 3))
    return np.isin(np.ascontiguousarray(a).view(dt).ravel(), np.ascontiguousarray(b).view(dt))


def instantiate_fields(
    bank: FieldBank,
    anchors: Anchors,
    keyframe_id: int,
    points_W: Tensor | np.ndarray,
    rng: np.random.Generator,
) -> Tensor:
    """Create the fields a new keyframe needs and anchor them to it.

    Args:
        bank: Field bank to add to.
        anchors: Anchoring (the keyframe must be registered with ``anchors.add_keyframe``).
        keyframe_id: The new keyframe (parent of the new fields).
        points_W: ``[P, 3]`` world points back-projected from its valid depth.
        rng: Draws the grid shift.

    Returns:
        ``[n]`` long ids of the new fields.
    """
    return add_planned_fields(bank, anchors, keyframe_id, plan_fields(bank, points_W, rng))


def plan_fields(
    bank: FieldBank, points_W: Tensor | np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Centres of the fields a keyframe's points need (reads the bank, changes nothing).

    Args:
        bank: Field bank (its live centres cover points already).
        points_W: ``[P, 3]`` world points back-projected from the keyframe's valid depth.
        rng: Draws the grid shift.

    Returns:
        ``[n, 3]`` float64 centres.
    """
    p = torch.as_tensor(points_W).detach().cpu().double().numpy().reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    radius = bank.radius_m
    shift = rng.uniform(0.0, 2.0 * radius / math.sqrt(3.0), size=3)
    centers = bank.centers_W()[bank.alive_ids()].cpu().double().numpy()
    return new_field_centers(p, centers, radius, shift)


def add_planned_fields(
    bank: FieldBank, anchors: Anchors, keyframe_id: int, centers_W: np.ndarray
) -> Tensor:
    """Create fields at ``centers_W [n, 3]`` (from :func:`plan_fields`) with parent
    ``keyframe_id``; returns their ids."""
    if centers_W.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=bank.device)
    n = centers_W.shape[0]
    ids = bank.add_fields(torch.from_numpy(centers_W).float(), [int(keyframe_id)] * n)
    anchors.attach(ids)
    return ids
