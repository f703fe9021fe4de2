"""The prior's CPU hot paths as numba kernels: depth fusion, and the trilinear lookup that the
query kernel (``map.numba_kernels``) inlines.

Importing this module needs numba; ``map.prior_fusion`` and ``map.cpu_kernels`` import it only
when numba is installed. The arithmetic follows the torch reference (``map.prior_fusion``,
``map.prior.FieldPrior.sample``) in float32, so both agree up to float rounding.

Why hand-written: fusing one 640x360 keyframe visits ~260k grid points in each of the 10-30
fields it sees; as torch ops on a 2-core CPU that is ~30 ms per field, here ~1 ms.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ngm_service.map.prior import NO_DATA_RGB, NO_DATA_S, TSDF_SCALE

_F32 = np.float32
_SCALE = _F32(TSDF_SCALE)
_INV_SCALE = _F32(1.0 / TSDF_SCALE)


@njit(inline="always")
def _update_voxel(tsdf, weight, rgb, cweight, lin, s, near, image, vi, ui, wmax, use_color):
    """Running averages of one grid point with one observation."""
    w = np.int64(weight[lin])
    wf = _F32(w)
    old = _F32(tsdf[lin]) * _INV_SCALE
    new = (old * wf + s) / (wf + _F32(1.0))
    tsdf[lin] = np.int16(np.floor(new * _SCALE + _F32(0.5)))
    weight[lin] = np.uint8(min(w + 1, wmax))
    if use_color and near:
        cw = np.int64(cweight[lin])
        cwf = _F32(cw)
        for ch in range(3):
            o = _F32(rgb[3 * lin + ch])
            x = _F32(image[vi, ui, ch])
            rgb[3 * lin + ch] = np.uint8(np.floor((o * cwf + x) / (cwf + _F32(1.0)) + _F32(0.5)))
        cweight[lin] = np.uint8(min(cw + 1, wmax))


_BLOCK = 8
"""Grid points per edge of the blocks that fusion culls as a whole."""


@njit(inline="always")
def _block_visible(R, x0, y0, z0, m0, m1, m2, radius, spacing, fx, fy, cx, cy, W, H, dmin,
                   tau, tile, tiles_max):  # fmt: skip
    """False when a block of grid points cannot change: behind the camera, outside the image,
    over pixels without valid depth, or wholly more than tau behind the deepest surface seen
    over its footprint (``tiles_max``: deepest valid depth of each ``tile``-pixel tile)."""
    u0, u1, v0, v1 = np.inf, -np.inf, np.inf, -np.inf
    zmin = np.inf
    unbounded = False
    for c in range(8):
        px = -radius + _F32(x0 + (m0 - 1) * (c >> 2)) * spacing
        py = -radius + _F32(y0 + (m1 - 1) * ((c >> 1) & 1)) * spacing
        pz = -radius + _F32(z0 + (m2 - 1) * (c & 1)) * spacing
        zc = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + R[2, 3]
        zmin = min(zmin, zc)
        if not zc > dmin:
            unbounded = True  # a corner at or behind the near plane: any pixel may be hit
            continue
        xc = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + R[0, 3]
        yc = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + R[1, 3]
        u, v = fx * xc / zc + cx, fy * yc / zc + cy
        u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
    if unbounded:
        if u1 < u0:  # every corner behind the near plane: nothing in the block is in front
            return False
        u0, u1, v0, v1 = -1.0, np.float64(W), -1.0, np.float64(H)
    # the box of the corners' projections holds every point's projection (convex hull)
    ua, ub = max(0, np.int64(np.floor(u0))), min(W - 1, np.int64(np.ceil(u1)))
    va, vb = max(0, np.int64(np.floor(v0))), min(H - 1, np.int64(np.ceil(v1)))
    if ua > ub or va > vb:
        return False
    deepest = _F32(0.0)
    for ty in range(va // tile, vb // tile + 1):
        for tx in range(ua // tile, ub // tile + 1):
            deepest = max(deepest, tiles_max[ty, tx])
    return deepest > 0 and zmin <= deepest + tau


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def fuse(tsdf, weight, rgb, cweight, slots, T_C_F, intr, depth, image, tiles_max, tile,
         n, spacing, radius, tau, dmin, dmax, wmax, use_color, counts):  # fmt: skip
    """Fuse one depth image into the grids of fields ``slots`` (projective TSDF).

    Blocks of ``_BLOCK``^3 grid points that cannot change are skipped as a whole (most of a
    field behind a wall, or outside the view: 2.4x faster on a four-room apartment).

    Args:
        tsdf, weight: int16 / uint8 flat ``[C * n^3]`` grids (updated in place).
        rgb, cweight: uint8 flat ``[C * n^3 * 3]`` / ``[C * n^3]`` (or size 1 without colour).
        slots: int64 ``[m]`` distinct slots; T_C_F: float32 ``[m, 3, 4]`` camera from field.
        intr: float32 ``[4]`` fx, fy, cx, cy; depth: float32 ``[H, W]`` (0 = missing);
            image: uint8 ``[H, W, 3]``.
        tiles_max, tile: float32 deepest valid depth of every ``tile`` x ``tile`` pixels.
        n, spacing, radius: grid points per axis, their spacing and the field radius.
        tau, dmin, dmax: truncation and valid depth range, metres; wmax: weight cap.
        counts: int64 ``[m * blocks]`` written: updated grid points per (field, block).
    """
    H, W = depth.shape
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    inv_tau = _F32(1.0) / tau
    nb = (n + _BLOCK - 1) // _BLOCK
    per_field = nb * nb * nb
    for item in prange(slots.shape[0] * per_field):
        j, b = item // per_field, item % per_field
        x0, y0, z0 = (b // (nb * nb)) * _BLOCK, ((b // nb) % nb) * _BLOCK, (b % nb) * _BLOCK
        m0, m1, m2 = min(_BLOCK, n - x0), min(_BLOCK, n - y0), min(_BLOCK, n - z0)
        f = slots[j]
        R = T_C_F[j]
        counts[item] = 0
        if not _block_visible(R, x0, y0, z0, m0, m1, m2, radius, spacing, fx, fy, cx, cy, W,
                              H, dmin, tau, tile, tiles_max):  # fmt: skip
            continue
        hits = 0
        for x in range(x0, x0 + m0):
            px = -radius + _F32(x) * spacing
            for y in range(y0, y0 + m1):
                py = -radius + _F32(y) * spacing
                row = ((f * n + x) * n + y) * n
                for z in range(z0, z0 + m2):
                    pz = -radius + _F32(z) * spacing
                    zc = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + R[2, 3]
                    if not zc > dmin:
                        continue
                    xc = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + R[0, 3]
                    yc = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + R[1, 3]
                    uf = fx * xc / zc + cx + _F32(0.5)
                    vf = fy * yc / zc + cy + _F32(0.5)
                    if not (uf >= 0 and uf < W and vf >= 0 and vf < H):
                        continue
                    ui, vi = np.int64(uf), np.int64(vf)  # truncation = floor for u, v >= 0
                    d = depth[vi, ui]
                    if not (d > dmin and d <= dmax):
                        continue
                    sdf = d - zc
                    if sdf < -tau:
                        continue
                    s = min(_F32(1.0), sdf * inv_tau)
                    _update_voxel(
                        tsdf, weight, rgb, cweight, row + z, s, abs(sdf) < tau, image, vi, ui,
                        wmax, use_color,
                    )  # fmt: skip
                    hits += 1
        counts[item] = hits


@njit(inline="always")
def prior_at(u0, u1, u2, f, n, tsdf, weight, rgb, cweight, use_color, out):
    """Trilinear prior of field ``f`` at unit-cube point ``u`` over its observed corners.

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
    base = ((f * n + i0) * n + i1) * n + i2
    cov, acc = _F32(0.0), _F32(0.0)
    ccov, r, g, b = _F32(0.0), _F32(0.0), _F32(0.0), _F32(0.0)
    for c in range(8):
        d0, d1, d2 = c >> 2, (c >> 1) & 1, c & 1
        t0 = f0 if d0 else _F32(1.0) - f0
        t1 = f1 if d1 else _F32(1.0) - f1
        t2 = f2 if d2 else _F32(1.0) - f2
        wt = t0 * t1 * t2
        idx = base + (d0 * n + d1) * n + d2
        if weight[idx] > 0:
            cov += wt
            acc += wt * (_F32(tsdf[idx]) * _INV_SCALE)
        if use_color and cweight[idx] > 0:
            ccov += wt
            r += wt * (_F32(rgb[3 * idx]) * _F32(1.0 / 255.0))
            g += wt * (_F32(rgb[3 * idx + 1]) * _F32(1.0 / 255.0))
            b += wt * (_F32(rgb[3 * idx + 2]) * _F32(1.0 / 255.0))
    if cov > 0:
        out[3] = acc / max(cov, _F32(1e-12))
    if ccov > 0:
        inv = _F32(1.0) / max(ccov, _F32(1e-12))
        out[0], out[1], out[2] = r * inv, g * inv, b * inv
    return cov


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
                  skip, tau, ptsdf, pweight, pn, mask, sub, out):  # fmt: skip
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
        ptsdf, pweight, pn: the prior grids (flat) and points per axis.
        mask, sub: uint8 ``[B, nc, nc, nc]`` marked cells of ``sub`` voxels per edge
            (``nc = cells / sub``; ``map.numba_surface.mark_surface_cells``).
        out: float32 ``[B, cells + 1, cells + 1, cells + 1]`` written.
    """
    K = 2 if local.shape[1] >= 2 else 1
    m = cells + 1
    nc = mask.shape[1]
    one = np.zeros(1, np.uint8)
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
                        cov = prior_at(u[0], u[1], u[2], best_f[q], pn, ptsdf, pweight,
                                       one, one, False, pv)  # fmt: skip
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
def prior_gradient(p_W, ids, dist, T_W_F, inv_2r, xi, skip, eps, ptsdf, pweight, pn, grad):
    """Gradient (per metre) of the blended prior s at points, by central differences of each
    field's prior with the blending weights of the point itself (they vary slowly).

    Args:
        p_W: float32 ``[N, 3]``; ids, dist: ``[N, K]`` nearest fields (-1 / inf missing).
        T_W_F, inv_2r, xi, skip: field poses, 1 / (2 r), distance factor, skip weight.
        eps: half step, metres; ptsdf, pweight, pn: the prior grids and points per axis.
        grad: float32 ``[N, 3]`` written (0 where no field has seen the point).
    """
    N, K = ids.shape
    one = np.zeros(1, np.uint8)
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
                cov = prior_at(u[0], u[1], u[2], f, pn, ptsdf, pweight, one, one, False, pv)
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
                    prior_at(u[0], u[1], u[2], f, pn, ptsdf, pweight, one, one, False, pv)
                    diff += _F32(sign) * pv[3]
                grad[n, a] += w[q] * diff / (_F32(2.0) * eps)
