"""Projective TSDF fusion of a depth image into the prior grids of the fields it sees.

For every grid point of a field in view: project it into the keyframe (nearest pixel), take
``sdf = depth - z`` (z-depth difference, as Open3D's TSDF), skip it when ``sdf < -tau``
(occluded), and average ``min(1, sdf / tau)`` into the point with weight 1 (capped count, so
old observations fade slowly); colour is averaged where ``|sdf| < tau``. The grid is in the
field's frame: the field's current pose places it, and a graph update later moves it with the
field. On CPU the loop runs in numba (``map.numba_prior``), elsewhere as torch ops (the
reference; tests compare both).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.geometry import invert_se3_np
from ngm_service.core.types import Intrinsics
from ngm_service.map.prior import FUSION_BLOCK, TSDF_SCALE, FieldPrior

logger = logging.getLogger(__name__)

FUSE_CHUNK = 8
"""(field, block) items a fusion thread takes at a time: most blocks are culled at once and
the visible ones cluster, so equal static halves leave a thread idle (the 199-field repair of
a 4-room loop closure: 2.04 -> 1.91 s median, and 1.87-2.54 -> 1.85-1.94 s spread)."""


def fields_in_view(
    centers_W: np.ndarray,
    T_W_C: np.ndarray,
    intrinsics: Intrinsics,
    radius_m: float,
    far_m: float,
) -> np.ndarray:
    """bool ``[F]``: the field's cube (bounding sphere r sqrt 3) meets the camera frustum
    within ``far_m``."""
    if len(centers_W) == 0:
        return np.zeros(0, bool)
    T_C_W = invert_se3_np(np.asarray(T_W_C, np.float64))
    c = np.asarray(centers_W, np.float64) @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    rad = radius_m * math.sqrt(3.0)
    ok = (c[:, 2] > -rad) & (c[:, 2] < far_m + rad)
    sides = (
        (0, intrinsics.fx, intrinsics.cx, intrinsics.width),
        (1, intrinsics.fy, intrinsics.cy, intrinsics.height),
    )
    # the four side planes through the camera centre (image edges), normals pointing inwards
    for axis, focal, centre, size in sides:
        for edge, sign in ((-0.5, 1.0), (size - 0.5, -1.0)):
            normal = np.zeros(3)
            normal[axis] = sign * focal
            normal[2] = -sign * (edge - centre)
            ok &= c @ (normal / np.linalg.norm(normal)) > -rad
    return ok


def fuse_keyframe(
    prior: FieldPrior,
    slots: Tensor,
    T_W_F: Tensor,
    T_W_C: np.ndarray,
    intrinsics: Intrinsics,
    depth_m: np.ndarray,
    rgb: np.ndarray,
    truncation_m: float,
    depth_range_m: tuple[float, float],
    keyframe_id: int | None = None,
    changed_boxes: list[np.ndarray] | None = None,
) -> int:
    """Fuse one keyframe into the grids of ``slots``.

    Args:
        prior: The bank's prior grids.
        slots: int64 ``[m]`` distinct field slots to update.
        T_W_F: ``[m, 4, 4]`` their current world poses.
        T_W_C: ``[4, 4]`` keyframe pose; intrinsics, depth_m ``[H, W]`` (0 = missing) and
            rgb ``[H, W, 3]`` uint8: the keyframe.
        truncation_m: tau.
        depth_range_m: Valid depth (min, max).
        keyframe_id: Recorded as a contributor of every slot it reached.
        changed_boxes: Appended: world boxes ``[k, 2, 3]`` (min, max) around the grid points
            whose values changed (blocks of ``FUSION_BLOCK``^3 points; whole fields on the
            torch path), for the mesh cache.

    Returns:
        Grid points updated.
    """
    slots = torch.as_tensor(slots, dtype=torch.long).reshape(-1)
    if slots.numel() == 0:
        return 0
    T_C_W = invert_se3_np(np.asarray(T_W_C, np.float64))
    T_C_F = T_C_W[None] @ torch.as_tensor(T_W_F).detach().cpu().double().numpy()
    depth = np.ascontiguousarray(depth_m, np.float32)
    image = np.ascontiguousarray(rgb, np.uint8)
    done = None
    if prior.device.type == "cpu":
        done = _fuse_numba(
            prior, slots, T_C_F, intrinsics, depth, image, truncation_m, depth_range_m
        )
    if done is None:
        hits = fuse_torch(
            prior, slots, T_C_F, intrinsics, depth, image, truncation_m, depth_range_m
        )
        blocks = None  # which of a field's points changed is not known: all of them
    else:
        hits, blocks = done
    if changed_boxes is not None:
        changed_boxes.append(changed_world_boxes(prior, T_W_F, hits > 0, blocks))
    if keyframe_id is not None:
        for j, (s, h) in enumerate(zip(slots.tolist(), hits.tolist(), strict=True)):
            if h > 0:
                prior.note_contributor(s, keyframe_id, invert_se3_np(T_C_F[j]))
    return int(hits.sum())


def _fuse_numba(
    prior: FieldPrior,
    slots: Tensor,
    T_C_F: np.ndarray,
    intr: Intrinsics,
    depth: np.ndarray,
    image: np.ndarray,
    tau: float,
    depth_range_m: tuple[float, float],
) -> np.ndarray | None:
    """Per-slot hits and the ``[m, blocks]`` changed blocks of the numba kernel, or None
    without numba (or while it compiles in the background: a call now would wait for numba's
    compiler lock, seconds to a minute)."""
    from ngm_service.map import cpu_kernels

    if cpu_kernels.loading():
        return None
    try:
        import numba

        from ngm_service.map import numba_prior
    except ImportError:
        return None
    m, n, f32 = slots.numel(), prior.n, np.float32
    pg = prior.kernel_arrays()
    nb = prior.bricks.nb
    per, nbl = nb**3, -(-nb // 2)
    blocks = np.arange(m * nbl**3, dtype=np.int64)
    counts, changed = np.zeros(m * per, np.int64), np.zeros(len(blocks), np.uint8)
    need, seen = np.zeros(m * per, np.uint8), np.zeros(m * per, np.uint64)
    args = (
        np.ascontiguousarray(T_C_F[:, :3, :4], f32),
        np.array([intr.fx, intr.fy, intr.cx, intr.cy], f32),
        depth, image, *_depth_tiles(depth, depth_range_m, numba_prior), n,
        f32(prior.spacing_m), f32(prior.radius_m), f32(tau), f32(depth_range_m[0]),
        f32(depth_range_m[1]), int(prior.cfg.max_weight), prior.color,
    )  # fmt: skip
    slots_np = slots.numpy().astype(np.int64)
    with numba.parallel_chunksize(FUSE_CHUNK):
        numba_prior.fuse(pg, slots_np, blocks, _ALL, *args, counts, changed, need, seen)
        todo = np.flatnonzero(need)
        if len(todo):  # bricks seen for the first time, or free ones now near a surface
            j, b = np.divmod(todo, per)
            prior.bricks.provide(
                torch.from_numpy(slots_np[j]), torch.from_numpy(b),
                torch.from_numpy(need[todo]), torch.from_numpy(seen[todo].view(np.int64)),
            )  # fmt: skip
            first_free = todo[need[todo] == 1]
            counts[first_free] = _popcount(seen[first_free])
            changed[np.unique(_block_of(first_free, nb))] = 1
            todo = todo[need[todo] == 2]
        if len(todo):  # now with their surface rows
            again = np.unique(_block_of(todo, nb))
            only = np.zeros(m * per, np.uint8)
            only[todo] = 1
            ch = np.zeros(len(again), np.uint8)
            numba_prior.fuse(prior.kernel_arrays(), slots_np, again, only, *args, counts, ch,
                             need, seen)  # fmt: skip
            changed[again] |= ch
    return counts.reshape(m, -1).sum(axis=1), changed.reshape(m, -1).astype(bool)


_ALL = np.zeros(0, np.uint8)
"""``only`` of the fusion kernel: every brick."""


def _block_of(bricks: np.ndarray, nb: int) -> np.ndarray:
    """Fusion block item (``j nbl^3 + block``) of brick items ``j nb^3 + brick``."""
    j, b = np.divmod(bricks, nb**3)
    nbl = -(-nb // 2)
    bx, by, bz = b // (nb * nb) // 2, (b // nb) % nb // 2, b % nb // 2
    return j * nbl**3 + (bx * nbl + by) * nbl + bz


def _popcount(bits: np.ndarray) -> np.ndarray:
    """Set bits of each uint64."""
    return np.unpackbits(bits.view(np.uint8).reshape(-1, 8), axis=1).sum(axis=1)


def changed_world_boxes(
    prior: FieldPrior, T_W_F: Tensor, slot_hit: np.ndarray, blocks: np.ndarray | None
) -> np.ndarray:
    """float64 ``[k, 2, 3]`` world boxes (min, max) of the changed grid blocks of each slot
    (``blocks``: bool ``[m, nb^3]``; None: the whole cube of every slot with a hit)."""
    B = FUSION_BLOCK
    n, sp, r = prior.n, float(prior.spacing_m), float(prior.radius_m)
    nb = -(-n // B)
    if blocks is None:
        rows = np.flatnonzero(slot_hit)
        lo_i = np.zeros((len(rows), 3), np.int64)
        hi_i = np.full((len(rows), 3), n - 1, np.int64)
    else:
        rows, b = np.nonzero(blocks)
        ijk = np.stack([b // (nb * nb), (b // nb) % nb, b % nb], 1)
        lo_i, hi_i = ijk * B, np.minimum(ijk * B + B - 1, n - 1)
    if not len(rows):
        return np.zeros((0, 2, 3))
    lo_F, hi_F = -r + lo_i * sp, -r + hi_i * sp  # [k, 3] in the field frame
    corners = np.stack(
        [np.where([(c >> 2) & 1, (c >> 1) & 1, c & 1], hi_F, lo_F) for c in range(8)], 1
    )  # [k, 8, 3]
    T = torch.as_tensor(T_W_F).detach().cpu().double().numpy()[rows]
    world = np.einsum("kij,kcj->kci", T[:, :3, :3], corners) + T[:, None, :3, 3]
    return np.stack([world.min(1), world.max(1)], 1)


_TILE = 8
"""Pixels per edge of the depth tiles the fusion kernel culls blocks with."""


def _depth_tiles(
    depth: np.ndarray, depth_range_m: tuple[float, float], kernels: Any
) -> tuple[np.ndarray, int]:
    """float32 ``[ceil(H / 8), ceil(W / 8), 2]`` deepest valid depth of each 8 x 8 tile (0:
    none) and its nearest where all are valid (0: not all), and the tile size, by the numba
    kernel of ``kernels`` (``map.numba_prior.depth_tiles``)."""
    H, W = depth.shape
    out = np.empty((-(-H // _TILE), -(-W // _TILE), 2), np.float32)
    lo, hi = (np.float32(v) for v in depth_range_m)
    kernels.depth_tiles(np.ascontiguousarray(depth, np.float32), lo, hi, _TILE, out)
    return out, _TILE


def grid_points_F(prior: FieldPrior) -> Tensor:
    """float32 ``[n^3, 3]`` grid points in the field frame (x-major, as the flat grids)."""
    axis = -prior.radius_m + torch.arange(prior.n, dtype=torch.float32) * np.float32(
        prior.spacing_m
    )
    gx, gy, gz = torch.meshgrid(axis, axis, axis, indexing="ij")
    return torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)


def fuse_torch(
    prior: FieldPrior,
    slots: Tensor,
    T_C_F: np.ndarray,
    intr: Intrinsics,
    depth: np.ndarray,
    image: np.ndarray,
    tau: float,
    depth_range_m: tuple[float, float],
) -> np.ndarray:
    """The fusion as torch ops on the prior's device (reference and GPU path), on dense copies
    of the fields' grids that replace their bricks afterwards; per-slot hits."""
    dev = prior.device
    p_F = grid_points_F(prior).to(dev)
    depth_t = torch.from_numpy(depth).to(dev)
    image_t = torch.from_numpy(image).to(dev)
    H, W = depth.shape
    lo, hi = (torch.tensor(v, dtype=torch.float32) for v in depth_range_m)
    tau32 = torch.tensor(tau, dtype=torch.float32)
    wmax = int(prior.cfg.max_weight)
    hits = np.zeros(slots.numel(), np.int64)
    g = prior.dense(slots)
    for j in range(slots.numel()):
        R = torch.from_numpy(T_C_F[j, :3, :3].astype(np.float32)).to(dev)
        t = torch.from_numpy(T_C_F[j, :3, 3].astype(np.float32)).to(dev)
        p_C = p_F @ R.T + t
        xc, yc, zc = p_C[:, 0], p_C[:, 1], p_C[:, 2]
        ok = zc > lo
        zs = torch.where(ok, zc, torch.ones_like(zc))
        uf = torch.floor(intr.fx * xc / zs + intr.cx + 0.5)
        vf = torch.floor(intr.fy * yc / zs + intr.cy + 0.5)
        ok &= (uf >= 0) & (uf < W) & (vf >= 0) & (vf < H)
        ui = uf.clamp(0, W - 1).long()
        vi = vf.clamp(0, H - 1).long()
        d = depth_t[vi, ui]
        ok &= (d > lo) & (d <= hi)
        sdf = d - zc
        ok &= sdf >= -tau32
        idx = torch.nonzero(ok, as_tuple=True)[0]
        hits[j] = idx.numel()
        if not hits[j]:
            continue
        s = torch.clamp(sdf[idx] / tau32, max=1.0)
        w = g.weight[j, idx].to(torch.int64)
        wf = w.to(torch.float32)
        old = g.tsdf[j, idx].to(torch.float32) * np.float32(1.0 / TSDF_SCALE)
        new = (old * wf + s) / (wf + 1.0)
        g.tsdf[j, idx] = torch.floor(new * np.float32(TSDF_SCALE) + 0.5).to(torch.int16)
        g.weight[j, idx] = torch.clamp(w + 1, max=wmax).to(torch.uint8)
        if prior.color:
            near = idx[sdf[idx].abs() < tau32]
            cw = g.color_weight[j, near].to(torch.int64)
            cwf = cw.to(torch.float32)[:, None]
            x = image_t[vi[near], ui[near]].to(torch.float32)
            o = g.rgb[j, near].to(torch.float32)
            g.rgb[j, near] = torch.floor((o * cwf + x) / (cwf + 1.0) + 0.5).to(torch.uint8)
            g.color_weight[j, near] = torch.clamp(cw + 1, max=wmax).to(torch.uint8)
    if hits.any():
        prior.store_dense(slots, *g)
    return hits


def fuse_into_bank(
    bank: object,
    keyframe_id: int,
    T_W_C: np.ndarray,
    intrinsics: Intrinsics,
    depth_m: np.ndarray,
    rgb: np.ndarray,
    changed_boxes: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Fuse a keyframe into the prior of every live field of ``bank`` whose cube it sees
    (``changed_boxes``: appended, the world boxes around what changed, see
    :func:`fuse_keyframe`).

    Returns:
        int64 slots that were considered (empty without prior or valid depth).
    """
    prior: FieldPrior | None = getattr(bank, "prior", None)
    cfg = bank.cfg  # type: ignore[attr-defined]
    depth = np.asarray(depth_m, np.float32)
    valid = (depth > cfg.min_depth_m) & (depth <= cfg.max_depth_m)
    if prior is None or not valid.any():
        return np.empty(0, np.int64)
    ids = bank.alive_ids().cpu()  # type: ignore[attr-defined]
    centers = bank.centers_W()[ids.to(bank.device)].cpu().double().numpy()  # type: ignore[attr-defined]
    tau = float(bank.truncation_m)  # type: ignore[attr-defined]
    far = float(depth[valid].max()) + tau
    seen = fields_in_view(centers, T_W_C, intrinsics, float(bank.radius_m), far)  # type: ignore[attr-defined]
    slots = ids[torch.from_numpy(seen)]
    T_W_F = bank.T_W_F[slots.to(bank.device)]  # type: ignore[attr-defined]
    fuse_keyframe(
        prior, slots, T_W_F, T_W_C, intrinsics, depth, rgb, tau,
        (cfg.min_depth_m, cfg.max_depth_m), keyframe_id, changed_boxes,
    )  # fmt: skip
    return slots.numpy()
