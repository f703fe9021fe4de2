"""Reads of the prior's brick storage (``map.prior_bricks``) inside numba kernels.

Every kernel that reads the prior takes its grids as one tuple ``pg = (table, tsdf, weight,
rgb, color_weight, free_weight, nb)`` (``BrickPools.kernel_arrays``) and reaches a grid point
``(x, y, z)`` of slot ``f`` through :func:`entry` (its brick's table entry) and :func:`local`
(its place in the brick). Importing this module needs numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ngm_service.map.prior_bricks import BRICK_CELLS, TSDF_SCALE, UNOBSERVED

_CELLS = BRICK_CELLS
_FREE = np.int16(TSDF_SCALE)
_UNOBSERVED = np.int16(UNOBSERVED)


@njit(inline="always")
def entry(pg, f, x, y, z):
    """Table entry (int64) of the brick of grid point ``(x, y, z)`` of slot ``f``."""
    nb = pg[6]
    return np.int64(pg[0][((f * nb + (x >> 2)) * nb + (y >> 2)) * nb + (z >> 2)])


@njit(inline="always")
def local(x, y, z):
    """Place of grid point ``(x, y, z)`` in its brick."""
    return ((x & 3) * 4 + (y & 3)) * 4 + (z & 3)


@njit(inline="always")
def tsdf_of(pg, e, lo):
    """The int16 tsdf of point ``lo`` of the brick of entry ``e`` (``UNOBSERVED`` where never
    observed, ``TSDF_SCALE`` where a free brick observed it)."""
    if e >= 0:
        return pg[1][e * _CELLS + lo]
    if e == -1:
        return _UNOBSERVED
    return _FREE if pg[5][(-2 - e) * _CELLS + lo] > 0 else _UNOBSERVED


@njit(inline="always")
def tsdf_at(pg, f, x, y, z):
    """The int16 tsdf of grid point ``(x, y, z)`` of slot ``f``."""
    return tsdf_of(pg, entry(pg, f, x, y, z), local(x, y, z))
