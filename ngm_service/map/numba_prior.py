"""The prior's depth fusion as a numba kernel (``fuse``), the CPU hot path of ``map.prior_fusion``.

The lookups of the fused prior (``prior_at``, which the query kernel ``map.numba_kernels``
inlines, ``prior_sample`` for training and the torch query path, and the blended
``prior_volumes`` / ``prior_gradient`` for meshing) live in ``map.numba_prior_blend`` and are
re-exported here.

Importing this module needs numba; ``map.prior_fusion`` and ``map.cpu_kernels`` import it only
when numba is installed. The arithmetic follows the torch reference (``map.prior_fusion``,
``map.prior.FieldPrior.sample``) in float32, so both agree up to float rounding.

Why hand-written: fusing one 640x360 keyframe visits ~260k grid points in each of the 10-30
fields it sees; as torch ops on a 2-core CPU that is ~30 ms per field, here ~1 ms; and the
kernel writes the sparse bricks (``map.prior_bricks``) directly.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ngm_service.map.numba_bricks import local
from ngm_service.map.numba_prior_blend import prior_at, prior_gradient, prior_sample, prior_volumes
from ngm_service.map.prior import TSDF_SCALE
from ngm_service.map.prior_bricks import BRICK, BRICK_CELLS

__all__ = ["depth_tiles", "fuse", "prior_at", "prior_gradient", "prior_sample", "prior_volumes"]

_F32 = np.float32
_SCALE = _F32(TSDF_SCALE)
_INV_SCALE = _F32(1.0 / TSDF_SCALE)


@njit(inline="always")
def _update_voxel(tsdf, weight, rgb, cweight, lin, s, near, image, vi, ui, wmax, use_color):
    """Running averages of one grid point with one observation; returns whether what a
    query reads changed (its s, that it is observed, or its colour), not just its counts."""
    w = np.int64(weight[lin])
    wf = _F32(w)
    before = tsdf[lin]
    old = _F32(before) * _INV_SCALE
    new = (old * wf + s) / (wf + _F32(1.0))
    tsdf[lin] = np.int16(np.floor(new * _SCALE + _F32(0.5)))
    weight[lin] = np.uint8(min(w + 1, wmax))
    changed = w == 0 or tsdf[lin] != before
    if use_color and near:
        cw = np.int64(cweight[lin])
        cwf = _F32(cw)
        changed = changed or cw == 0
        for ch in range(3):
            o = rgb[3 * lin + ch]
            x = _F32(image[vi, ui, ch])
            rgb[3 * lin + ch] = np.uint8(np.floor((_F32(o) * cwf + x) / (cwf + _F32(1.0)) + 0.5))
            changed = changed or rgb[3 * lin + ch] != o
        cweight[lin] = np.uint8(min(cw + 1, wmax))
    return changed


_BRICK = BRICK
"""Grid points per edge of the bricks that fusion culls (and stores) as a whole."""
_CELLS = BRICK_CELLS


MAY_CHANGE, ALL_FREE = 1, 2
"""What ``_block_view`` says of a block besides 0 (nothing in it can change)."""
_FREE_MARGIN = _F32(1e-3)
"""Relative margin on tau of the all-free test (float rounding of the points' depths)."""


@njit(inline="always")
def _block_view(R, x0, y0, z0, m0, m1, m2, radius, spacing, fx, fy, cx, cy, W, H, dmin,
                tau, tile, tiles):  # fmt: skip
    """0 when a block of grid points cannot change: behind the camera, outside the image,
    over pixels without valid depth, or wholly more than tau behind the deepest surface seen
    over its footprint; ``ALL_FREE`` when every point projects into the image onto valid depth
    at least tau beyond it (each gets ``s = 1``, no colour: no need to project them one by
    one); else ``MAY_CHANGE``. ``tiles``: float32 ``[th, tw, 2]`` of ``depth_tiles``."""
    u0, u1, v0, v1 = np.inf, -np.inf, np.inf, -np.inf
    zmin, zmax = np.inf, -np.inf
    unbounded = False
    for c in range(8):
        px = -radius + _F32(x0 + (m0 - 1) * (c >> 2)) * spacing
        py = -radius + _F32(y0 + (m1 - 1) * ((c >> 1) & 1)) * spacing
        pz = -radius + _F32(z0 + (m2 - 1) * (c & 1)) * spacing
        zc = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + R[2, 3]
        zmin, zmax = min(zmin, zc), max(zmax, zc)
        if not zc > dmin:
            unbounded = True  # a corner at or behind the near plane: any pixel may be hit
            continue
        xc = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + R[0, 3]
        yc = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + R[1, 3]
        u, v = fx * xc / zc + cx, fy * yc / zc + cy
        u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
    if unbounded:
        if u1 < u0:  # every corner behind the near plane: nothing in the block is in front
            return 0
        u0, u1, v0, v1 = -1.0, np.float64(W), -1.0, np.float64(H)
    # the box of the corners' projections holds every point's projection (convex hull);
    # a point's pixel is its projection rounded, so all are in the image when the box is
    # within half a pixel of it
    inside = not unbounded and u0 >= -0.5 and u1 < W - 0.5 and v0 >= -0.5 and v1 < H - 0.5
    ua, ub = max(0, np.int64(np.floor(u0))), min(W - 1, np.int64(np.ceil(u1)))
    va, vb = max(0, np.int64(np.floor(v0))), min(H - 1, np.int64(np.ceil(v1)))
    if ua > ub or va > vb:
        return 0
    deepest, nearest = _F32(0.0), _F32(np.inf)
    for ty in range(va // tile, vb // tile + 1):
        for tx in range(ua // tile, ub // tile + 1):
            deepest = max(deepest, tiles[ty, tx, 0])
            nearest = min(nearest, tiles[ty, tx, 1])
    if not (deepest > 0 and zmin <= deepest + tau):
        return 0
    free = inside and zmin > dmin and nearest - zmax >= tau * (_F32(1.0) + _FREE_MARGIN)
    return ALL_FREE if free else MAY_CHANGE


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def fuse(pg, slots, items, only, T_C_F, intr, depth, image, tiles, tile, n, spacing,
         radius, tau, dmin, dmax, wmax, use_color, counts, changed, need, seen_out):  # fmt: skip
    """Fuse one depth image into the blocks ``items`` of fields ``slots`` (projective TSDF).

    A block (``2^3`` bricks of ``map.prior_bricks``) or a brick that cannot change is skipped
    as a whole (most of a field behind a wall, or outside the view). A brick that must first
    get a row (it was never observed, or it was free and now sees a surface) is not written:
    ``need`` says which row it needs. A brick never observed that sees free space only gets a
    free row with a count of 1 at the points ``seen_out`` holds; one that sees a surface is
    fused again once it has its row (``only``; the caller does both).

    Args:
        pg: the prior grids (``map.numba_bricks``), updated in place.
        slots: int64 ``[m]`` distinct slots; items: int64 ``[k]`` blocks to fuse,
            ``j nbl^3 + block`` for ``slots[j]`` (``nbl = ceil(nb / 2)`` blocks per axis).
        only: uint8 ``[m nb^3]``: fuse only the bricks marked 1 (size 0: all).
        T_C_F: float32 ``[m, 3, 4]`` camera from field.
        intr: float32 ``[4]`` fx, fy, cx, cy; depth: float32 ``[H, W]`` (0 = missing);
            image: uint8 ``[H, W, 3]``.
        tiles, tile: ``depth_tiles`` of every ``tile`` x ``tile`` pixels.
        n, spacing, radius: grid points per axis, their spacing and the field radius.
        tau, dmin, dmax: truncation and valid depth range, metres; wmax: weight cap.
        counts: int64 ``[m nb^3]`` updated grid points per brick (written where visited).
        changed: uint8 ``[k]`` written: 1 where a value a query reads changed in the block
            (the mesh recomputes what is near those blocks only).
        need: uint8 ``[m nb^3]``: 1 a free row, 2 a surface row (nothing was written).
        seen_out: uint64 ``[m nb^3]`` where ``need`` is 1: bit ``l`` for point ``l`` seen.
    """
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    H, W = depth.shape
    nb = pg[6]
    per, nbl = nb * nb * nb, (nb + 1) // 2
    for it in prange(items.shape[0]):
        j, blk = items[it] // (nbl * nbl * nbl), items[it] % (nbl * nbl * nbl)
        X, Y, Z = (blk // (nbl * nbl)) * 2, ((blk // nbl) % nbl) * 2, (blk % nbl) * 2
        R = T_C_F[j]
        changed[it] = 0
        m0, m1, m2 = min(8, n - 4 * X), min(8, n - 4 * Y), min(8, n - 4 * Z)
        if not _block_view(R, 4 * X, 4 * Y, 4 * Z, m0, m1, m2, radius, spacing, fx, fy, cx, cy,
                           W, H, dmin, tau, tile, tiles):  # fmt: skip
            continue
        for sub in range(8):
            bx, by, bz = X + (sub >> 2), Y + ((sub >> 1) & 1), Z + (sub & 1)
            if bx >= nb or by >= nb or bz >= nb:
                continue
            b = (bx * nb + by) * nb + bz
            bi = j * per + b
            if only.shape[0] > 0 and only[bi] == 0:
                continue
            x0, y0, z0 = bx * _BRICK, by * _BRICK, bz * _BRICK
            k0, k1, k2 = min(_BRICK, n - x0), min(_BRICK, n - y0), min(_BRICK, n - z0)
            view = _block_view(R, x0, y0, z0, k0, k1, k2, radius, spacing, fx, fy, cx, cy, W, H,
                               dmin, tau, tile, tiles)  # fmt: skip
            if not view:
                continue
            e = np.int64(pg[0][slots[j] * per + b])
            if view == ALL_FREE:
                hits, seen, surf, ch = _free_brick(pg, e, x0, y0, z0, k0, k1, k2, image, wmax,
                                                   use_color)  # fmt: skip
            else:
                hits, seen, surf, ch = _fuse_brick(pg, e, R, x0, y0, z0, k0, k1, k2, spacing,
                                                   radius, fx, fy, cx, cy, W, H, depth, image,
                                                   tau, dmin, dmax, wmax, use_color)  # fmt: skip
            if e < 0 and hits > 0:
                if surf or e == -1:
                    need[bi] = 2 if surf else 1
                    seen_out[bi] = seen
                    continue
                ch = _count_free(pg[5], (-2 - e) * _CELLS, seen, wmax)
            counts[bi] = hits
            if ch:
                changed[it] = 1


@njit(inline="always")
def _free_brick(pg, e, x0, y0, z0, m0, m1, m2, image, wmax, use_color):
    """``_fuse_brick`` of a brick whose every point sees free space (``s = 1``, no colour)."""
    hits, seen, ch = 0, np.uint64(0), False
    one = _F32(1.0)
    for x in range(x0, x0 + m0):
        for y in range(y0, y0 + m1):
            for z in range(z0, z0 + m2):
                lo = local(x, y, z)
                hits += 1
                if e >= 0:
                    if _update_voxel(pg[1], pg[2], pg[3], pg[4], e * _CELLS + lo, one, False,
                                     image, 0, 0, wmax, use_color):  # fmt: skip
                        ch = True
                else:
                    seen |= np.uint64(1) << np.uint64(lo)
    return hits, seen, False, ch


@njit(inline="always")
def _fuse_brick(pg, e, R, x0, y0, z0, m0, m1, m2, spacing, radius, fx, fy, cx, cy, W, H,
                depth, image, tau, dmin, dmax, wmax, use_color):  # fmt: skip
    """The points of one brick (entry ``e``) in view: written where it has a surface row,
    else only looked at; returns (points updated, bits of those points, whether one is near
    a surface, whether a value a query reads changed)."""
    inv_tau = _F32(1.0) / tau
    hits, seen, surf, ch = 0, np.uint64(0), False, False
    for x in range(x0, x0 + m0):
        if surf and e < 0:
            break  # it needs a surface row: no point in looking further now
        px = -radius + _F32(x) * spacing
        for y in range(y0, y0 + m1):
            py = -radius + _F32(y) * spacing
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
                near = abs(sdf) < tau
                hits += 1
                lo = local(x, y, z)
                if e >= 0:
                    if _update_voxel(pg[1], pg[2], pg[3], pg[4], e * _CELLS + lo, s, near,
                                     image, vi, ui, wmax, use_color):  # fmt: skip
                        ch = True
                else:
                    seen |= np.uint64(1) << np.uint64(lo)
                    surf = surf or s < _F32(1.0) or (use_color and near)
    return hits, seen, surf, ch


@njit(inline="always")
def _count_free(fw, row, seen, wmax):
    """One more observation (s = 1) of the points ``seen`` (bits) of a free brick's row;
    returns whether one was unobserved before."""
    ch = False
    for lo in range(_CELLS):
        if seen & (np.uint64(1) << np.uint64(lo)):
            w = np.int64(fw[row + lo])
            ch = ch or w == 0
            fw[row + lo] = np.uint8(min(w + 1, wmax))
    return ch


@njit(parallel=True, nogil=True, boundscheck=False, cache=True)
def depth_tiles(depth, dmin, dmax, tile, out):
    """Per ``tile`` x ``tile`` pixel tile: ``out[..., 0]`` its deepest valid depth (``dmin <
    d <= dmax``; 0: none) and ``out[..., 1]`` its nearest depth where every pixel is valid
    (0 otherwise); ``out`` float32 ``[ceil(H / tile), ceil(W / tile), 2]``, written (the fusion
    kernel's culling input; as numpy ops 1.8 ms for a 640x360 image)."""
    H, W = depth.shape
    for tv in prange(out.shape[0]):
        for tu in range(out.shape[1]):
            out[tv, tu, 0], out[tv, tu, 1] = 0.0, np.inf
        for v in range(tv * tile, min(H, (tv + 1) * tile)):
            for tu in range(out.shape[1]):
                deep, near = out[tv, tu, 0], out[tv, tu, 1]
                for u in range(tu * tile, min(W, (tu + 1) * tile)):
                    d = depth[v, u]
                    if d > dmin and d <= dmax:
                        deep, near = max(deep, d), min(near, d)
                    else:
                        near = -np.inf
                out[tv, tu, 0], out[tv, tu, 1] = deep, near
        for tu in range(out.shape[1]):
            if not out[tv, tu, 1] > 0:
                out[tv, tu, 1] = 0.0
