"""Marching one batch of mesh blocks: on the fields' priors (``mesh_prior``), or on a coarse
pass and the fine samples near the surface of prior + network, then refined and coloured
(``mesh_weld.finish_blocks``). ``queries.mesh`` drives it over the blocks that changed."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ngm_service.core.transfer import read_back, upload
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries import mesh_blocks as mb
from ngm_service.queries.blend import blend
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh_cache import MeshStats
from ngm_service.queries.mesh_prior import prior_block_volumes
from ngm_service.queries.mesh_weld import Block, finish_blocks, march

SeenFn = Callable[[torch.Tensor, float], torch.Tensor]
"""(p_W [N, 3], depth margin metres) -> bool [N]: some keyframe has seen the point."""


def _query_unique(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    idx: np.ndarray,
    spacing_m: float,
    seen: Callable[[torch.Tensor], torch.Tensor] | None = None,
    prior_only: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SDF (metres, NaN = unobserved) at unique lattice indices: (unique idx, sdf, inverse).

    Unseen samples are evaluated too and masked on the device, so that the answer comes back
    in one read (issue 17; the coarse pass, the only one with ``seen``, has few samples).
    """
    lo = idx.min(0)
    extent = idx.max(0) - lo + 1
    flat, inverse = np.unique(mb.encode(idx, lo, extent), return_inverse=True)
    uniq = np.stack(np.unravel_index(flat, tuple(int(e) for e in extent)), 1) + lo
    p_W = upload(torch.from_numpy((uniq * spacing_m).astype(np.float32)), bank.device)
    out = blend(bank, index, p_W, cfg, prior_only=prior_only)
    ok = out.observed if seen is None else out.observed & seen(p_W)
    # NaN = unobserved (outside every field, or unseen): no surface there
    s = torch.where(ok, out.s * float(bank.truncation_m), torch.nan)
    return uniq, read_back(s), inverse.reshape(-1)


def compute_blocks(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    grid: mb.Grid,
    blocks: np.ndarray,
    stats: MeshStats,
    seen_fn: SeenFn | None = None,
    prior_first: bool = False,
    cells: tuple[np.ndarray, int] | None = None,
) -> dict[tuple[int, int, int], Block]:
    """Coarse pass, fine evaluation and marching cubes of the given blocks (on the prior alone
    with ``prior_first``, then refined onto prior + network in ``finish_blocks``; ``cells``:
    the blocks' cell masks near the prior's surface and voxels per cell edge)."""
    n = grid.cells + 1
    if len(blocks) == 0:
        return {}
    volumes = None
    t0 = time.perf_counter()
    if prior_first:
        masks, sub = cells if cells is not None else (None, None)
        volumes = prior_block_volumes(bank, index, cfg, grid, blocks, masks, sub)
    if volumes is not None:  # the prior on the whole lattice is cheaper than a coarse pass
        stats.fine_points += volumes.size
        return _march_and_finish(bank, index, cfg, grid, blocks, volumes, stats, seen_fn,
                                 prior_first, t0)  # fmt: skip
    nc3 = grid.coarse_per_block + 3
    if grid.factor > 1:
        cidx = np.concatenate([mb.coarse_indices(grid, b) for b in blocks])
        margin = float(bank.truncation_m) + grid.factor * grid.voxel_m * 0.87
        seen = None if seen_fn is None else (lambda p: seen_fn(p, margin))
        spacing = grid.factor * grid.voxel_m
        _, csdf, cinv = _query_unique(bank, index, cfg, cidx, spacing, seen, prior_first)
        stats.coarse_points += len(csdf)
        coarse = csdf[cinv].reshape(len(blocks), nc3, nc3, nc3)
    plans, fidx = [], []
    for j, b in enumerate(blocks):
        if grid.factor > 1:
            needed, volume = mb.fine_plan(grid, coarse[j])
        else:
            needed, volume = np.ones((n, n, n), bool), np.zeros((n, n, n), np.float32)
        local = np.argwhere(needed)
        plans.append((volume, local))
        fidx.append(mb.fine_indices(grid, b, local))
    allf = np.concatenate(fidx) if fidx else np.empty((0, 3), np.int64)
    fvals = np.empty(0, np.float32)
    if len(allf):
        _, fsdf, finv = _query_unique(bank, index, cfg, allf, grid.voxel_m, None, prior_first)
        stats.fine_points += len(fsdf)
        fvals = fsdf[finv]
    start = 0
    for volume, local in plans:
        volume[local[:, 0], local[:, 1], local[:, 2]] = fvals[start : start + len(local)]
        start += len(local)
    volumes = [volume for volume, _ in plans]
    return _march_and_finish(bank, index, cfg, grid, blocks, volumes, stats, seen_fn,
                             prior_first, t0)  # fmt: skip


def _march_and_finish(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    grid: mb.Grid,
    blocks: np.ndarray,
    volumes: Any,
    stats: MeshStats,
    seen_fn: SeenFn | None,
    prior_first: bool,
    t0: float,
) -> dict[tuple[int, int, int], Block]:
    """Marching cubes of each block's SDF volume, then refinement and colour
    (``finish_blocks``); the time since ``t0`` and after the march counts as evaluation."""
    t1 = time.perf_counter()
    out = {
        tuple(int(v) for v in b): march(vol, b, grid)
        for b, vol in zip(blocks, volumes, strict=True)
    }
    t2 = time.perf_counter()
    finish_blocks(bank, index, cfg, grid, out, seen_fn, prior_first)
    stats.evaluate_s += (t1 - t0) + (time.perf_counter() - t2)
    stats.march_s += t2 - t1
    return out
