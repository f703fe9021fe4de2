"""The CPU query hot path as numba kernels: nearest fields, and encoding + MLP + blend per point.

Importing this module needs numba; :mod:`ngm_service.map.cpu_kernels` imports it only when
numba is installed and decides when these kernels run.

Why hand-written: a 1,000-point SDF query through the torch path is ~100 small tensor ops
(sort by field, bucket padding, MLP rows, scatter back), each costing 10-100 us of dispatch on a
2-core CPU, around one compiled encoding kernel: 4.3 ms in all. Here each point is evaluated
start to end by one loop iteration (its k fields: unit-cube transform, permutohedral lattice,
hash gather, MLP, weighted sum), with no intermediate tensors.

The arithmetic follows the torch implementation (``map.encoding_permuto``) in float32 operation
by operation, so both paths agree to float rounding (tests compare them). The MLP dot products
may be reassociated (``fastmath`` there only) so that they vectorise.
"""

from __future__ import annotations

import numpy as np
from numba import int64, njit, prange

from ngm_service.map.numba_prior import prior_at

_CHUNK = 32  # points per parallel work item (scratch buffers are allocated per item)
_F32 = np.float32


@njit(inline="always")
def _nearest_rem0(e):
    """The nearer multiple of 4 (ties go down), as ``PermutohedralEncoding._nearest_rem0``."""
    v = e * _F32(0.25)
    up = np.ceil(v) * _F32(4.0)
    down = np.floor(v) * _F32(4.0)
    return up if up - e < e - down else down


@njit(inline="always")
def _key(rem0, rank, vtx, mask):
    return (int64(rem0) + vtx - 4 * int64(rank > 3 - vtx)) & mask


@njit(inline="always")
def _row(m0, m1, m2, r0, r1, r2, vtx, mask, primes, lo):
    """Table row of simplex vertex ``vtx`` (the hash of ``PermutohedralEncoding._hash``)."""
    h = (
        _key(m0, r0, vtx, mask) * primes[0]
        + _key(m1, r1, vtx, mask) * primes[1]
        + _key(m2, r2, vtx, mask) * primes[2]
    )
    return lo + (h & mask)


@njit(inline="always")
def _d(rank, j, t):
    """``t`` where the coordinate has rank ``3 - j`` (a select, no branch)."""
    return t if rank == 3 - j else _F32(0.0)


@njit(inline="always")
def _level_rows(u0, u1, u2, sh, sf, lo, mask, primes, rows, wts, j):
    """Table rows and weights of the 4 simplex vertices of one lattice level at ``u``, into
    ``rows[j:j + 4]`` and ``wts[j:j + 4]``."""
    c0 = (u0 + sh[0]) * sf[0]
    c1 = (u1 + sh[1]) * sf[1]
    c2 = (u2 + sh[2]) * sf[2]
    s21 = c2 + c1
    e0, e1, e2, e3 = s21 + c0, s21 - c0, c2 - _F32(2.0) * c1, _F32(-3.0) * c2
    m0, m1, m2, m3 = _nearest_rem0(e0), _nearest_rem0(e1), _nearest_rem0(e2), _nearest_rem0(e3)
    sum_r = int64((m0 + m1 + m2 + m3) * _F32(0.25))  # a sum of multiples of 4: exact
    x0, x1, x2, x3 = e0 - m0, e1 - m1, e2 - m2, e3 - m3
    a01, a02, a03 = int64(x0 < x1), int64(x0 < x2), int64(x0 < x3)
    a12, a13, a23 = int64(x1 < x2), int64(x1 < x3), int64(x2 < x3)
    r0 = a01 + a02 + a03 + sum_r
    r1 = (1 - a01) + a12 + a13 + sum_r
    r2 = (1 - a02) + (1 - a12) + a23 + sum_r
    r3 = (1 - a03) + (1 - a13) + (1 - a23) + sum_r
    o0 = int64(r0 > 3) - int64(r0 < 0)
    o1 = int64(r1 > 3) - int64(r1 < 0)
    o2 = int64(r2 > 3) - int64(r2 < 0)
    o3 = int64(r3 > 3) - int64(r3 < 0)
    r0, r1, r2, r3 = r0 - 4 * o0, r1 - 4 * o1, r2 - 4 * o2, r3 - 4 * o3
    m0, m1 = m0 - _F32(4 * o0), m1 - _F32(4 * o1)
    m2, m3 = m2 - _F32(4 * o2), m3 - _F32(4 * o3)
    q = _F32(0.25)
    t0, t1, t2, t3 = (e0 - m0) * q, (e1 - m1) * q, (e2 - m2) * q, (e3 - m3) * q
    D0 = _d(r0, 0, t0) + _d(r1, 0, t1) + _d(r2, 0, t2) + _d(r3, 0, t3)
    D1 = _d(r0, 1, t0) + _d(r1, 1, t1) + _d(r2, 1, t2) + _d(r3, 1, t3)
    D2 = _d(r0, 2, t0) + _d(r1, 2, t1) + _d(r2, 2, t2) + _d(r3, 2, t3)
    D3 = _d(r0, 3, t0) + _d(r1, 3, t1) + _d(r2, 3, t2) + _d(r3, 3, t3)
    w0, w1, w2, w3 = _F32(1.0) + D0 - D3, D1 - D0, D2 - D1, D3 - D2
    i0 = _row(m0, m1, m2, r0, r1, r2, 0, mask, primes, lo)
    i1 = _row(m0, m1, m2, r0, r1, r2, 1, mask, primes, lo)
    i2 = _row(m0, m1, m2, r0, r1, r2, 2, mask, primes, lo)
    i3 = _row(m0, m1, m2, r0, r1, r2, 3, mask, primes, lo)
    rows[j], rows[j + 1], rows[j + 2], rows[j + 3] = i0, i1, i2, i3
    wts[j], wts[j + 1], wts[j + 2], wts[j + 3] = w0, w1, w2, w3


@njit(inline="always")
def _gather(table, rows, wts, L, C, stride, feat):
    """``feat[l C + c] = sum_v wts[4 l + v] table[rows[4 l + v] + c stride]``.

    Apart from the index maths, so that the 4 L C loads (mostly cache misses: the tables of a
    few dozen fields exceed the caches) are independent and overlap (1,000 points: -20 %)."""
    for lvl in range(L):
        j = 4 * lvl
        for c in range(C):
            o = c * stride
            feat[lvl * C + c] = (
                wts[j] * table[rows[j] + o]
                + wts[j + 1] * table[rows[j + 1] + o]
                + wts[j + 2] * table[rows[j + 2] + o]
                + wts[j + 3] * table[rows[j + 3] + o]
            )


@njit(fastmath={"reassoc", "contract", "nsz"}, nogil=True, boundscheck=False)
def _mlp_add(w1, b1, w2, b2, feat, hid, weight, acc):
    """``acc += weight * (w2 relu(w1 feat + b1) + b2)`` (one field's MLP at one point)."""
    H, D = w1.shape
    for j in range(H):
        s = _F32(0.0)
        for d in range(D):
            s += w1[j, d] * feat[d]
        s += b1[j]
        hid[j] = s if s > 0 else _F32(0.0)
    for j in range(acc.shape[0]):
        s = _F32(0.0)
        for d in range(H):
            s += w2[j, d] * hid[d]
        acc[j] += weight * (s + b2[j])


@njit(inline="always")
def _raw_weights(dist, ids, n, xi, w):
    """Unnormalised blending weights ``exp(-xi (d_k - d_1))`` of point n (0 where missing)."""
    d0 = dist[n, 0]
    for k in range(w.shape[0]):
        w[k] = np.exp(-xi * (dist[n, k] - d0)) if ids[n, k] >= 0 else _F32(0.0)


@njit(inline="always")
def _normalise(w, skip):
    """Normalise, drop weights below ``skip``, renormalise (as ``queries.blend.find_pairs``);
    returns the total before normalising (0: no field votes)."""
    K = w.shape[0]
    raw = _F32(0.0)
    for k in range(K):
        raw += w[k]
    total = max(raw, _F32(1e-30))
    kept = _F32(0.0)
    for k in range(K):
        w[k] = w[k] / total
        if w[k] < skip:
            w[k] = _F32(0.0)
        kept += w[k]
    kept = max(kept, _F32(1e-30))
    for k in range(K):
        w[k] = w[k] / kept
    return raw


@njit(inline="always")
def _unit_cube(p_W, n, T_W_F, f, inv_2r, u, k):
    """``u[k] = R^T (p - t) / (2 r) + 1/2`` of point n in field f."""
    d0 = p_W[n, 0] - T_W_F[f, 0, 3]
    d1 = p_W[n, 1] - T_W_F[f, 1, 3]
    d2 = p_W[n, 2] - T_W_F[f, 2, 3]
    R = T_W_F[f]
    u[k, 0] = (R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2) * inv_2r + _F32(0.5)
    u[k, 1] = (R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2) * inv_2r + _F32(0.5)
    u[k, 2] = (R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2) * inv_2r + _F32(0.5)


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def permuto_blend(p_W, ids, dist, T_W_F, shift, sf, table, w1, b1, w2, b2, residual,
                  radius, inv_2r, xi, skip, table_size, primes,
                  pg, pn, use_prior, use_color, with_net,
                  out, observed):  # fmt: skip
    """Blended raw outputs ``(r, g, b, s)`` at N points; 1 where no field covers the point.

    Args:
        p_W: float32 ``[N, 3]`` points, world frame.
        ids, dist: int64 / float32 ``[N, K]`` nearest fields (-1 / inf where missing).
        T_W_F: float32 ``[cap, 4, 4]`` field poses; shift: float32 ``[cap, L, 3]``.
        sf: float32 ``[L, 3]`` lattice scale factors; table: float32 flat ``[cap, C, L, T]``.
        w1, b1, w2, b2: float32 per-field MLP weights (``FieldBank.params``).
        residual: uint8 ``[cap]``: the field's network is evaluated (0: its output is zero,
            as a field's on the prior before its first step, and is skipped).
        radius, inv_2r, xi, skip: float32 field radius r, 1 / (2 r) (rounded once, as the
            torch path does), distance factor, skip weight.
        table_size: T; primes: int64 ``[3]`` hash factors already reduced mod T.
        pg, pn: the prior grids (``map.numba_bricks``) and their points per axis;
            use_prior: add the prior and weigh by its coverage; use_color: the prior has
            colour; with_net: False evaluates the prior alone.
        out: float32 ``[N, 4]`` written; observed: bool ``[N]`` written.
    """
    N, K = ids.shape
    L = sf.shape[0]
    H, D = w1.shape[1], w1.shape[2]
    C = D // L
    mask = table_size - 1
    stride = L * table_size
    for item in prange((N + _CHUNK - 1) // _CHUNK):
        feat = np.empty(D, np.float32)
        hid = np.empty(H, np.float32)
        acc = np.empty(4, np.float32)
        w = np.empty(K, np.float32)
        u = np.empty((K, 3), np.float32)
        pv = np.empty((K, 4), np.float32)
        rows = np.empty(4 * L, np.int64)
        wts = np.empty(4 * L, np.float32)
        for n in range(item * _CHUNK, min(N, (item + 1) * _CHUNK)):
            observed[n] = dist[n, 0] < radius
            if not observed[n]:
                out[n, :] = _F32(1.0)
                continue
            _raw_weights(dist, ids, n, xi, w)
            for k in range(K):
                if w[k] > 0:
                    _unit_cube(p_W, n, T_W_F, ids[n, k], inv_2r, u, k)
                    if use_prior:
                        w[k] *= prior_at(u[k, 0], u[k, 1], u[k, 2], ids[n, k], pn, pg,
                                         use_color, pv[k])  # fmt: skip
            if not _normalise(w, skip) > 0:
                observed[n] = False
                out[n, :] = _F32(1.0)
                continue
            acc[:] = _F32(0.0)
            for k in range(K):
                if w[k] <= 0:
                    continue
                f = ids[n, k]
                if with_net and residual[f]:
                    for lvl in range(L):
                        lo = f * C * stride + lvl * table_size
                        sh, sfl = shift[f, lvl], sf[lvl]
                        _level_rows(u[k, 0], u[k, 1], u[k, 2], sh, sfl, lo, mask, primes,
                                    rows, wts, 4 * lvl)  # fmt: skip
                    _gather(table, rows, wts, L, C, stride, feat)
                    _mlp_add(w1[f], b1[f], w2[f], b2[f], feat, hid, w[k], acc)
                if use_prior:
                    for j in range(4):
                        acc[j] += w[k] * pv[k, j]
            out[n, :] = acc


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def knn_brute(p_W, centers_W, max_dist_m, ids, dist):
    """The K nearest centres of every point by exhaustive search (fast for a few hundred).

    Args:
        p_W: float32 ``[N, 3]`` points; centers_W: float64 ``[F, 3]`` centres.
        max_dist_m: Centres at this distance or farther count as missing.
        ids: int64 ``[N, K]`` written: rows of ``centers_W`` by distance, -1 where missing.
        dist: float32 ``[N, K]`` written: distances, inf where missing.
    """
    N, K = ids.shape
    F = centers_W.shape[0]
    bound = max_dist_m * max_dist_m
    for item in prange((N + _CHUNK - 1) // _CHUNK):
        best = np.empty(K, np.float64)
        for n in range(item * _CHUNK, min(N, (item + 1) * _CHUNK)):
            best[:] = bound
            ids[n, :] = -1
            x, y, z = np.float64(p_W[n, 0]), np.float64(p_W[n, 1]), np.float64(p_W[n, 2])
            for f in range(F):
                dx, dy, dz = x - centers_W[f, 0], y - centers_W[f, 1], z - centers_W[f, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if not d2 < best[K - 1]:  # (also skips NaN: such a point has no neighbour)
                    continue
                j = K - 1  # insertion into the sorted best list
                while j > 0 and best[j - 1] > d2:
                    best[j] = best[j - 1]
                    ids[n, j] = ids[n, j - 1]
                    j -= 1
                best[j] = d2
                ids[n, j] = f
            for k in range(K):
                dist[n, k] = np.sqrt(best[k]) if ids[n, k] >= 0 else np.inf
