"""Which points some keyframe has seen: in its frustum, with valid depth, not deeper than the
observed surface plus a margin (the evaluation protocol's culling rule, with the map's poses).

Used to keep meshes out of space no camera has observed (behind walls the fields are
unconstrained and would otherwise produce spurious surfaces).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ngm_service.core.transfer import upload

DepthLookup = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""(keyframe rows [M], v [M], u [M]) -> depth metres [M] (0 = missing)."""

_PAIRS_PER_CHUNK = 2_000_000
_KEYFRAMES_PER_PASS = 16
COMPACT_ON = frozenset({"cpu"})
"""Device types on which each pass tests only the points no earlier pass saw (a ``nonzero``
and boolean indexing: free on CPU, where it saves most of the later passes' work); elsewhere
every pass tests every point and ORs its answer in, so that nothing waits for the device
(issue 17; the mesh calls this once per block batch)."""


def seen_mask(
    p_W: torch.Tensor,
    T_W_C: torch.Tensor,
    intr: torch.Tensor,
    image_hw: tuple[int, int],
    depth_at: DepthLookup,
    margin_m: float,
) -> torch.Tensor:
    """bool [N]: a keyframe sees the point in front of (or within ``margin_m`` behind) its depth.

    Keyframes are tested in passes of 16; on CPU each pass tests only the points no earlier
    pass saw (:data:`COMPACT_ON`). The poses and intrinsics are copied to the points' device
    (asynchronously); ``depth_at`` gets keyframe rows on the poses' device and pixels on the
    points' device, and is sync-free where it answers on the points' device.

    Args:
        p_W: [N, 3] points, world frame.
        T_W_C: [K, 4, 4] keyframe poses.
        intr: [K, 4] (fx, fy, cx, cy).
        image_hw: (H, W) of the keyframes.
        depth_at: Depth lookup of keyframe rows at integer pixels.
        margin_m: Allowed depth beyond the observed surface, metres.

    Returns:
        The mask (on the points' device).
    """
    n, k = p_W.shape[0], T_W_C.shape[0]
    seen = torch.zeros(n, dtype=torch.bool, device=p_W.device)
    if n == 0 or k == 0:
        return seen
    p_all = p_W.float()
    # the keyframe rows index the caller's tables where those live (the store: on the host)
    T_dev, intr_dev = upload(T_W_C, p_W.device), upload(intr, p_W.device)
    compact = p_W.device.type in COMPACT_ON
    for k0 in range(0, k, _KEYFRAMES_PER_PASS):
        stop = min(k, k0 + _KEYFRAMES_PER_PASS)
        rows = torch.arange(k0, stop, device=T_W_C.device)
        cams = (T_dev[k0:stop], intr_dev[k0:stop], rows)
        step = max(1, _PAIRS_PER_CHUNK // len(rows))
        if not compact:  # fixed shapes: every point, its answer ORed in
            for start in range(0, n, step):
                part = slice(start, start + step)
                hit = _seen_by(p_all[part], *cams, image_hw, depth_at, margin_m)
                seen[part] = seen[part] | hit
            continue
        todo = torch.nonzero(~seen, as_tuple=True)[0]
        if todo.numel() == 0:
            break
        for start in range(0, todo.numel(), step):
            idx = todo[start : start + step]
            hit = _seen_by(p_all[idx], *cams, image_hw, depth_at, margin_m)
            seen[idx[hit]] = True
    return seen


def _seen_by(
    p: torch.Tensor,
    T_W_C: torch.Tensor,
    intr: torch.Tensor,
    rows: torch.Tensor,
    image_hw: tuple[int, int],
    depth_at: DepthLookup,
    margin_m: float,
) -> torch.Tensor:
    """bool [n]: one of these keyframes sees the point."""
    H, W = image_hw
    R_C_W = T_W_C[:, :3, :3].transpose(1, 2).float()
    t_W = T_W_C[:, :3, 3].float()
    p_C = torch.einsum("kij,knj->kni", R_C_W, p[None] - t_W[:, None, :])  # [K, n, 3]
    z = p_C[..., 2]
    zc = z.clamp_min(1e-6)
    u = torch.round(p_C[..., 0] / zc * intr[:, None, 0] + intr[:, None, 2])
    v = torch.round(p_C[..., 1] / zc * intr[:, None, 1] + intr[:, None, 3])
    inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    uu = u.clamp(0, W - 1).long().reshape(-1)
    vv = v.clamp(0, H - 1).long().reshape(-1)
    kk = rows[:, None].expand(z.shape).reshape(-1)
    # a lookup answering on the host (the keyframe store) is copied over without blocking
    d = upload(depth_at(kk, vv, uu), z.device).reshape(z.shape)
    return (inside & (d > 0) & (z <= d + margin_m)).any(0)
