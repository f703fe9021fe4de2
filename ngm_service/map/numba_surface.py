"""Where the priors hold a surface, as numba kernels: the mesh extracts only there.

A mesh block of 32^3 voxels at 2 cm is 0.64 m on a side, and a wall through it fills a few
per cent of it; evaluating the prior on its whole lattice was half of a mesh's time. These
kernel marks the cells (a few voxels on a side) within reach of a prior grid point near the
fused surface; ``numba_prior.prior_volumes`` evaluates the blended prior only at their corners.

Importing this module needs numba (``map.cpu_kernels`` imports it only when numba is there).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ngm_service.map.numba_bricks import local, tsdf_at, tsdf_of
from ngm_service.map.prior_bricks import UNOBSERVED


@njit(inline="always")
def _sign_change(pg, f, t, x, y, z, n):
    """Whether the prior changes sign between grid point ``(x, y, z)`` (tsdf ``t``) and a
    next one along an axis (a steep projective TSDF at a grazing view can cross zero between
    two points that are both far from zero)."""
    neg = t < 0
    for a in range(3):
        xa, ya, za = x + (a == 0), y + (a == 1), z + (a == 2)
        if xa == n or ya == n or za == n:
            continue
        tn = tsdf_at(pg, f, xa, ya, za)
        if tn != UNOBSERVED and (tn < 0) != neg:
            return True
    return False


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def mark_surface_cells(pg, ids, T_W_F, n, spacing, radius, limit, reach, cell_m, lo, extent,
                       out):  # fmt: skip
    """Mark every cell within ``reach`` (per axis) of an observed prior grid point of fields
    ``ids`` with ``|tsdf| < limit`` or a change of sign to the next grid point.

    Args:
        pg: the prior grids (``map.numba_bricks``).
        ids: int64 ``[m]`` fields; T_W_F: float64 ``[cap, 4, 4]``.
        n, spacing, radius: grid points per axis, their spacing and the field radius.
        limit: int16 units of |s| below which a grid point is near the surface.
        reach: metres; cell_m: cell edge, metres (cell ``c`` spans ``[c, c + 1) cell_m``).
        lo, extent: int64 ``[3]`` first cell and cells per axis of ``out``.
        out: uint8 flat ``[extent0 * extent1 * extent2]``, x-major, set to 1 where marked.
    """
    e0, e1, e2 = extent[0], extent[1], extent[2]
    inv = 1.0 / cell_m
    nb = pg[6]
    per = nb * nb * nb
    for item in prange(ids.shape[0] * per):
        j, b = item // per, item % per
        f = ids[j]
        e = np.int64(pg[0][f * per + b])
        if e == -1:
            continue  # never observed
        R = T_W_F[f]
        x0, y0, z0 = (b // (nb * nb)) * 4, ((b // nb) % nb) * 4, (b % nb) * 4
        for x in range(x0, min(x0 + 4, n)):
            px = -radius + x * spacing
            for y in range(y0, min(y0 + 4, n)):
                py = -radius + y * spacing
                for z in range(z0, min(z0 + 4, n)):
                    t = tsdf_of(pg, e, local(x, y, z))
                    if t == UNOBSERVED:
                        continue
                    if (t >= limit or t <= -limit) and not _sign_change(pg, f, t, x, y, z, n):
                        continue
                    pz = -radius + z * spacing
                    wx = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + R[0, 3]
                    wy = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + R[1, 3]
                    wz = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + R[2, 3]
                    a0 = max(np.int64(np.floor((wx - reach) * inv)) - lo[0], 0)
                    a1 = min(np.int64(np.floor((wx + reach) * inv)) - lo[0], e0 - 1)
                    b0 = max(np.int64(np.floor((wy - reach) * inv)) - lo[1], 0)
                    b1 = min(np.int64(np.floor((wy + reach) * inv)) - lo[1], e1 - 1)
                    c0 = max(np.int64(np.floor((wz - reach) * inv)) - lo[2], 0)
                    c1 = min(np.int64(np.floor((wz + reach) * inv)) - lo[2], e2 - 1)
                    for a in range(a0, a1 + 1):
                        for bb in range(b0, b1 + 1):
                            for c in range(c0, c1 + 1):
                                out[(a * e1 + bb) * e2 + c] = 1
