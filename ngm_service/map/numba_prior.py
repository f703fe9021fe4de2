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


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def fuse(tsdf, weight, rgb, cweight, slots, T_C_F, intr, depth, image,
         n, spacing, radius, tau, dmin, dmax, wmax, use_color, counts):  # fmt: skip
    """Fuse one depth image into the grids of fields ``slots`` (projective TSDF).

    Args:
        tsdf, weight: int16 / uint8 flat ``[C * n^3]`` grids (updated in place).
        rgb, cweight: uint8 flat ``[C * n^3 * 3]`` / ``[C * n^3]`` (or size 1 without colour).
        slots: int64 ``[m]`` distinct slots; T_C_F: float32 ``[m, 3, 4]`` camera from field.
        intr: float32 ``[4]`` fx, fy, cx, cy; depth: float32 ``[H, W]`` (0 = missing);
            image: uint8 ``[H, W, 3]``.
        n, spacing, radius: grid points per axis, their spacing and the field radius.
        tau, dmin, dmax: truncation and valid depth range, metres; wmax: weight cap.
        counts: int64 ``[m * n]`` written: updated grid points per (field, x slice).
    """
    H, W = depth.shape
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    inv_tau = _F32(1.0) / tau
    for item in prange(slots.shape[0] * n):
        j = item // n
        x = item % n
        f = slots[j]
        R = T_C_F[j]
        px = -radius + _F32(x) * spacing
        hits = 0
        for y in range(n):
            py = -radius + _F32(y) * spacing
            row = ((f * n + x) * n + y) * n
            for z in range(n):
                pz = -radius + _F32(z) * spacing
                zc = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + R[2, 3]
                if not zc > dmin:
                    continue
                xc = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + R[0, 3]
                yc = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + R[1, 3]
                uf = np.floor(fx * xc / zc + cx + _F32(0.5))
                vf = np.floor(fy * yc / zc + cy + _F32(0.5))
                if not (uf >= 0 and uf < W and vf >= 0 and vf < H):
                    continue
                ui, vi = np.int64(uf), np.int64(vf)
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
