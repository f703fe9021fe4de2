"""The fused prior read back on CPU as numba kernels: the trilinear lookup of one field's prior
(``prior_at``, which the query kernel ``map.numba_kernels`` inlines), and the prior blended over
the nearest fields on the lattice of mesh blocks (``prior_volumes``) and its gradient
(``prior_gradient``), for meshing.

Importing this module needs numba; its callers reach it through ``map.numba_prior`` (the depth
fusion), which re-exports these kernels. The arithmetic follows the torch reference
(``map.prior.FieldPrior.sample``, ``queries.blend``) in float32, so both agree up to float
rounding.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ngm_service.map.numba_bricks import entry, local, tsdf_of
from ngm_service.map.prior import NO_DATA_RGB, NO_DATA_S, TSDF_SCALE, UNOBSERVED
from ngm_service.map.prior_bricks import BRICK_CELLS

_F32 = np.float32
_INV_SCALE = _F32(1.0 / TSDF_SCALE)


@njit(inline="always")
def prior_at(u0, u1, u2, f, n, pg, use_color, out):
    """Trilinear prior of field ``f`` at unit-cube point ``u`` over its observed corners
    (``pg``: the prior grids, ``map.numba_bricks``).

    Writes ``out[0:3]`` colour, ``out[3]`` s (as ``FieldPrior.sample``) and returns the
    coverage in [0, 1].
    """
    top = _F32(n - 1)
    g0, g1, g2 = u0 * top, u1 * top, u2 * top
    out[0], out[1], out[2], out[3] = NO_DATA_RGB, NO_DATA_RGB, NO_DATA_RGB, NO_DATA_S
    if not (g0 >= 0 and g0 <= top and g1 >= 0 and g1 <= top and g2 >= 0 and g2 <= top):
        return _F32(0.0)
    i0 = min(np.int64(np.floor(g0)), n - 2)
    i1 = min(np.int64(np.floor(g1)), n - 2)
    i2 = min(np.int64(np.floor(g2)), n - 2)
    f0, f1, f2 = g0 - _F32(i0), g1 - _F32(i1), g2 - _F32(i2)
    cov, acc = _F32(0.0), _F32(0.0)
    ccov, r, g, b = _F32(0.0), _F32(0.0), _F32(0.0), _F32(0.0)
    # the cell's eight corners in one brick (3 points in 4 along each axis): one table read
    one = (i0 & 3) != 3 and (i1 & 3) != 3 and (i2 & 3) != 3
    e1 = entry(pg, f, i0, i1, i2) if one else np.int64(-1)
    l1 = local(i0, i1, i2)
    if one and e1 == -1:
        return _F32(0.0)  # a brick never observed
    for c in range(8):
        d0, d1, d2 = c >> 2, (c >> 1) & 1, c & 1
        t0 = f0 if d0 else _F32(1.0) - f0
        t1 = f1 if d1 else _F32(1.0) - f1
        t2 = f2 if d2 else _F32(1.0) - f2
        wt = t0 * t1 * t2
        if one:
            e, lo = e1, l1 + d0 * 16 + d1 * 4 + d2
        else:
            x, y, z = i0 + d0, i1 + d1, i2 + d2
            e, lo = entry(pg, f, x, y, z), local(x, y, z)
        t = tsdf_of(pg, e, lo)
        if t != UNOBSERVED:  # (the weight array is not read: one array for the geometry)
            cov += wt
            acc += wt * (_F32(t) * _INV_SCALE)
        if use_color and e >= 0 and pg[4][e * BRICK_CELLS + lo] > 0:
            idx = 3 * (e * BRICK_CELLS + lo)
            rgb = pg[3]
            ccov += wt
            r += wt * (_F32(rgb[idx]) * _F32(1.0 / 255.0))
            g += wt * (_F32(rgb[idx + 1]) * _F32(1.0 / 255.0))
            b += wt * (_F32(rgb[idx + 2]) * _F32(1.0 / 255.0))
    if cov > 0:
        out[3] = acc / max(cov, _F32(1e-12))
    if ccov > 0:
        inv = _F32(1.0) / max(ccov, _F32(1e-12))
        out[0], out[1], out[2] = r * inv, g * inv, b * inv
    return cov


_SAMPLE_CHUNK = 256
"""Points per task of ``prior_sample`` (its scratch is allocated once per task)."""


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def prior_sample(field, u, n, pg, use_color, s, col, cov):
    """``FieldPrior.sample`` without autograd: the trilinear prior of ``field[p]`` at unit-cube
    point ``u[p]`` in one pass (the weights once for SDF and colour, no temporaries); a pair
    of field -1 is not read (no data there: coverage 0).

    Args:
        field: int64 ``[P]`` slots (-1: skip); u: float32 ``[P, 3]``; n: grid points per axis.
        pg: the prior grids (``map.numba_bricks``; colour unread without ``use_color``).
        s, col, cov: float32 ``[P]``, ``[P, 3]``, ``[P]`` written (as ``sample`` returns).
    """
    P = field.shape[0]
    for c in prange((P + _SAMPLE_CHUNK - 1) // _SAMPLE_CHUNK):
        pv = np.empty(4, np.float32)
        for p in range(c * _SAMPLE_CHUNK, min(P, (c + 1) * _SAMPLE_CHUNK)):
            if field[p] < 0:
                cov[p], s[p] = _F32(0.0), NO_DATA_S
                col[p, 0], col[p, 1], col[p, 2] = NO_DATA_RGB, NO_DATA_RGB, NO_DATA_RGB
                continue
            cov[p] = prior_at(u[p, 0], u[p, 1], u[p, 2], field[p], n, pg, use_color, pv)
            col[p, 0], col[p, 1], col[p, 2], s[p] = pv[0], pv[1], pv[2], pv[3]


@njit(inline="always")
def _unit(x, y, z, T_W_F, f, inv_2r, u):
    """``u = R^T (p - t) / (2 r) + 1/2`` of a point in field f (as ``numba_kernels``)."""
    d0, d1, d2 = x - T_W_F[f, 0, 3], y - T_W_F[f, 1, 3], z - T_W_F[f, 2, 3]
    R = T_W_F[f]
    u[0] = (R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2) * inv_2r + _F32(0.5)
    u[1] = (R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2) * inv_2r + _F32(0.5)
    u[2] = (R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2) * inv_2r + _F32(0.5)


@njit(inline="always")
def _in_marked_cell(mask, b, i, j, k, sub, nc):
    """Whether lattice point (i, j, k) of block b is a corner of a marked cell."""
    for ci in range(max(0, (i - 1) // sub), min(nc - 1, i // sub) + 1):
        for cj in range(max(0, (j - 1) // sub), min(nc - 1, j // sub) + 1):
            for ck in range(max(0, (k - 1) // sub), min(nc - 1, k // sub) + 1):
                if mask[b, ci, cj, ck]:
                    return True
    return False


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def prior_volumes(blocks, cells, voxel, local, centers, T_W_F, radius, search, inv_2r, xi,
                  skip, tau, pg, pn, mask, sub, out):  # fmt: skip
    """Blended prior SDF (metres, NaN where no field has seen the point) on the lattice of
    mesh blocks, as ``queries.blend.blend(prior_only=True)`` at ``(b cells + i) voxel``;
    only at the corners of the cells that ``mask`` marks (NaN elsewhere: marching cubes
    makes no triangle in a cube with an unobserved corner).

    Args:
        blocks: int64 ``[B, 3]`` block indices; cells: voxels per block edge; voxel: metres.
        local: int64 ``[B, F]`` candidate fields of each block (-1 padded): every field
            within ``search`` of some point of the block.
        centers: float64 ``[cap, 3]``; T_W_F: float32 ``[cap, 4, 4]``.
        radius, search, inv_2r, xi, skip, tau: field radius, neighbour search radius,
            1 / (2 r), distance factor, skip weight, truncation.
        pg, pn: the prior grids (``map.numba_bricks``) and points per axis.
        mask, sub: uint8 ``[B, nc, nc, nc]`` marked cells of ``sub`` voxels per edge
            (``nc = cells / sub``; ``map.numba_surface.mark_surface_cells``).
        out: float32 ``[B, cells + 1, cells + 1, cells + 1]`` written.
    """
    K = 2 if local.shape[1] >= 2 else 1
    m = cells + 1
    nc = mask.shape[1]
    for item in prange(blocks.shape[0] * m):
        b, i = item // m, item % m
        best_d = np.empty(K, np.float64)
        best_f = np.empty(K, np.int64)
        w = np.empty(K, np.float32)
        sv = np.empty(K, np.float32)
        u = np.empty(3, np.float32)
        pv = np.empty(4, np.float32)
        x = np.float32(np.float64(blocks[b, 0] * cells + i) * voxel)
        for j in range(m):
            y = np.float32(np.float64(blocks[b, 1] * cells + j) * voxel)
            for k in range(m):
                out[b, i, j, k] = np.nan
                if not _in_marked_cell(mask, b, i, j, k, sub, nc):
                    continue
                z = np.float32(np.float64(blocks[b, 2] * cells + k) * voxel)
                best_d[:] = search * search
                best_f[:] = -1
                for li in range(local.shape[1]):
                    f = local[b, li]
                    if f < 0:
                        break
                    dx = np.float64(x) - centers[f, 0]
                    dy = np.float64(y) - centers[f, 1]
                    dz = np.float64(z) - centers[f, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if not d2 < best_d[K - 1]:
                        continue
                    q = K - 1
                    while q > 0 and best_d[q - 1] > d2:
                        best_d[q] = best_d[q - 1]
                        best_f[q] = best_f[q - 1]
                        q -= 1
                    best_d[q] = d2
                    best_f[q] = f
                if best_f[0] < 0 or not np.float32(np.sqrt(best_d[0])) < radius:
                    continue
                d0 = np.float32(np.sqrt(best_d[0]))
                for q in range(K):
                    w[q] = _F32(0.0)
                    if best_f[q] >= 0:
                        _unit(x, y, z, T_W_F, best_f[q], inv_2r, u)
                        cov = prior_at(u[0], u[1], u[2], best_f[q], pn, pg, False, pv)
                        dq = np.float32(np.sqrt(best_d[q]))
                        w[q] = np.exp(-xi * (dq - d0)) * cov
                        sv[q] = pv[3]
                if not _normalise_weights(w, skip) > 0:
                    continue
                s = _F32(0.0)
                for q in range(K):
                    s += w[q] * sv[q]
                out[b, i, j, k] = s * tau


@njit(inline="always")
def _normalise_weights(w, skip):
    """As ``numba_kernels._normalise``: normalise, drop below ``skip``, renormalise; returns
    the raw total (0: nobody votes)."""
    raw = _F32(0.0)
    for k in range(w.shape[0]):
        raw += w[k]
    total = max(raw, _F32(1e-30))
    kept = _F32(0.0)
    for k in range(w.shape[0]):
        w[k] = w[k] / total
        if w[k] < skip:
            w[k] = _F32(0.0)
        kept += w[k]
    kept = max(kept, _F32(1e-30))
    for k in range(w.shape[0]):
        w[k] = w[k] / kept
    return raw


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def prior_gradient(p_W, ids, dist, T_W_F, inv_2r, xi, skip, eps, pg, pn, grad):
    """Gradient (per metre) of the blended prior s at points, by central differences of each
    field's prior with the blending weights of the point itself (they vary slowly).

    Args:
        p_W: float32 ``[N, 3]``; ids, dist: ``[N, K]`` nearest fields (-1 / inf missing).
        T_W_F, inv_2r, xi, skip: field poses, 1 / (2 r), distance factor, skip weight.
        eps: half step, metres; pg, pn: the prior grids and points per axis.
        grad: float32 ``[N, 3]`` written (0 where no field has seen the point).
    """
    N, K = ids.shape
    for n in prange(N):
        w = np.empty(K, np.float32)
        u = np.empty(3, np.float32)
        pv = np.empty(4, np.float32)
        grad[n, 0], grad[n, 1], grad[n, 2] = _F32(0.0), _F32(0.0), _F32(0.0)
        x, y, z = p_W[n, 0], p_W[n, 1], p_W[n, 2]
        for q in range(K):
            w[q] = _F32(0.0)
            f = ids[n, q]
            if f >= 0:
                _unit(x, y, z, T_W_F, f, inv_2r, u)
                cov = prior_at(u[0], u[1], u[2], f, pn, pg, False, pv)
                w[q] = np.exp(-xi * (dist[n, q] - dist[n, 0])) * cov
        if not _normalise_weights(w, skip) > 0:
            continue
        for q in range(K):
            if w[q] <= 0:
                continue
            f = ids[n, q]
            for a in range(3):
                diff = _F32(0.0)
                for sign in (1, -1):
                    e = _F32(sign) * eps
                    _unit(x + (e if a == 0 else _F32(0.0)), y + (e if a == 1 else _F32(0.0)),
                          z + (e if a == 2 else _F32(0.0)), T_W_F, f, inv_2r, u)  # fmt: skip
                    prior_at(u[0], u[1], u[2], f, pn, pg, False, pv)
                    diff += _F32(sign) * pv[3]
                grad[n, a] += w[q] * diff / (_F32(2.0) * eps)
