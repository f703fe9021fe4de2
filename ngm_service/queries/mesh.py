"""Mesh extraction: marching cubes over surface blocks only, welded, coloured, cached.

Steps: candidate blocks = blocks intersecting the spheres of the fields trained at least
``cfg.mesh_min_iterations`` steps (never the full bounding box); a coarse pass over them (one
blended query for all unique coarse samples) finds near-surface cells; the fine samples in those
cells are evaluated once each; marching cubes (scikit-image) per block; vertices are welded across
block seams by their lattice edge; colours come from a blended colour query. Block results are
kept in a ``MeshCache`` and recomputed only near fields that changed since the last extraction.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ngm_service.core.transfer import read_back, upload
from ngm_service.core.types import MeshResult
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries import mesh_blocks as mb
from ngm_service.queries.blend import blend, skip_distance_m
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh_prior import prior_block_volumes, prior_surface_blocks
from ngm_service.queries.mesh_weld import Block, crop, finish_blocks, march, weld

SeenFn = Callable[[torch.Tensor, float], torch.Tensor]
"""(p_W [N, 3], depth margin metres) -> bool [N]: some keyframe has seen the point."""


@dataclass
class MeshStats:
    """What the last extraction did (for tests, logs and benchmarks)."""

    candidate_blocks: int = 0
    computed_blocks: int = 0
    reused_blocks: int = 0
    surface_blocks: int = 0
    coarse_points: int = 0
    fine_points: int = 0
    setup_s: float = 0.0
    """Candidate blocks and the cache check."""
    evaluate_s: float = 0.0
    """Field evaluation: the prior's or the blend's volumes, the vertices' refinement and
    colours."""
    march_s: float = 0.0
    """Marching cubes."""
    weld_s: float = 0.0
    """Welding the blocks (and cropping)."""

    def timings(self) -> dict[str, float]:
        """The stage times, seconds."""
        return {
            "setup_s": self.setup_s,
            "evaluate_s": self.evaluate_s,
            "march_s": self.march_s,
            "weld_s": self.weld_s,
        }


@dataclass
class MeshCache:
    """Per-block results of previous extractions and the fields changed since.

    Call ``mark_dirty`` with every field id that was trained, added, moved or removed; the next
    extraction recomputes only blocks within reach of those fields (old and new positions).
    """

    blocks: dict[tuple[int, int, int], Block] = field(default_factory=dict)
    dirty: set[int] = field(default_factory=set)
    centers_W: dict[int, np.ndarray] = field(default_factory=dict)
    key: tuple | None = None
    last_stats: MeshStats = field(default_factory=MeshStats)

    def mark_dirty(self, field_ids: Any) -> None:
        """Record fields whose outputs or poses changed."""
        self.dirty.update(int(i) for i in np.asarray(field_ids).reshape(-1))

    def clear(self) -> None:
        """Forget every block (the next extraction recomputes all)."""
        self.blocks.clear()
        self.dirty.clear()
        self.centers_W.clear()
        self.key = None


def mesh_field_ids(bank: Any, min_iterations: int) -> torch.Tensor:
    """Alive fields trained at least ``min_iterations`` steps (all of them with the prior,
    which gives a field its geometry from the first keyframe)."""
    ids = bank.alive_ids().long()
    if min_iterations > 0 and getattr(bank, "prior", None) is None:
        ids = ids[bank.iterations[ids.to(bank.iterations.device)].cpu() >= min_iterations]
    return ids.cpu()


def extract_mesh(
    bank: Any,
    index: FieldIndex | None,
    cfg: QueryConfig,
    *,
    voxel_size_m: float | None = None,
    bounds: np.ndarray | None = None,
    cache: MeshCache | None = None,
    seen_fn: SeenFn | None = None,
) -> MeshResult:
    """Extract the zero level set of the blended SDF as a welded, coloured triangle mesh.

    Args:
        bank: The field bank.
        index: Ignored for the geometry (a subset index of trained fields is built); kept for
            the contract's signature.
        cfg: Query settings (block size, coarse factor, min iterations).
        voxel_size_m: Marching-cubes voxel (default ``cfg.mesh_voxel_size_m``).
        bounds: Optional [2, 3] (min, max) world region; faces outside are dropped.
        cache: Block cache reused between extractions (stats land in ``cache.last_stats``).
        seen_fn: Optional visibility test; space no keyframe has seen counts as unobserved
            (coarse samples, and every vertex of a kept face).

    Returns:
        The mesh in world coordinates (float32 vertices, int32 faces, uint8 colours).
    """
    del index
    steps = extract_mesh_steps(
        bank, cfg, voxel_size_m=voxel_size_m, bounds=bounds, cache=cache, seen_fn=seen_fn
    )
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def extract_mesh_steps(
    bank: Any,
    cfg: QueryConfig,
    *,
    voxel_size_m: float | None = None,
    bounds: np.ndarray | None = None,
    cache: MeshCache | None = None,
    seen_fn: SeenFn | None = None,
    unit_s: float | None = None,
) -> Generator[None, None, MeshResult]:
    """:func:`extract_mesh` as a generator that yields after every ``cfg.mesh_blocks_per_step``
    blocks (the engine serves fast queries in between) and returns the ``MeshResult``.

    With ``unit_s``, the batches are sized from the ones before (the first holds
    ``FIRST_BATCH_BLOCKS``) to take about ``unit_s`` each, never more than
    ``cfg.mesh_blocks_per_step``, and the set-up (candidate blocks) and the weld are units of
    their own. Fields marked dirty while it runs stay dirty for the next extraction.
    """
    t0 = time.perf_counter()
    voxel = float(voxel_size_m or cfg.mesh_voxel_size_m)
    cache = cache if cache is not None else MeshCache()
    box = None if bounds is None else np.asarray(bounds, np.float64).reshape(2, 3)
    cfg = cfg.model_copy(update={"skip_weight": cfg.mesh_skip_weight})
    prior_first = cfg.mesh_prior_first and getattr(bank, "prior", None) is not None
    grid = mb.make_grid(
        voxel, cfg.mesh_block_cells, cfg.mesh_coarse_factor, bank.truncation_m, cfg.mesh_band_factor
    )
    sub_index = FieldIndex(
        bank, mesh_field_ids(bank, cfg.mesh_min_iterations), kernels=cfg.cpu_kernels
    )
    centers = {int(i): c for i, c in zip(sub_index.field_ids, sub_index.centers_W, strict=True)}
    masks, sub = None, grid.cells  # cells of the blocks near the prior's surface
    if prior_first:
        ids = torch.from_numpy(sub_index.field_ids)
        blocks, masks, sub = prior_surface_blocks(bank, grid, ids, box)
    else:
        blocks = mb.candidate_blocks(grid, sub_index.centers_W, bank.radius_m, box)
    dirty, cache.dirty = cache.dirty, set()
    todo = _blocks_to_compute(cache, dirty, grid, blocks, centers, bank, cfg, box, seen_fn)
    stats = MeshStats(candidate_blocks=len(blocks), computed_blocks=int(todo.sum()))
    stats.reused_blocks = stats.candidate_blocks - stats.computed_blocks
    stats.setup_s = time.perf_counter() - t0
    keys = [tuple(int(v) for v in b) for b in blocks]
    kept = {k: cache.blocks[k] for k, t in zip(keys, todo, strict=True) if not t}
    compute = blocks[todo]
    cmasks = None if masks is None else masks[todo]
    most = cfg.mesh_blocks_per_step
    n = most if unit_s is None else min(most, FIRST_BATCH_BLOCKS)
    if unit_s is not None and len(compute):
        yield
    start, worst_s = 0, 0.0  # the slowest seconds per block of a batch so far
    while start < len(compute):
        part = slice(start, start + n)
        batch = compute[part]
        cells = None if cmasks is None else (cmasks[part], sub)
        t0_batch = time.perf_counter()
        kept.update(
            _compute_blocks(bank, sub_index, cfg, grid, batch, stats, seen_fn, prior_first, cells)
        )
        start += len(batch)
        if unit_s is not None:
            elapsed = time.perf_counter() - t0_batch
            worst_s = max(worst_s, elapsed / max(1, len(batch)))
            n = _next_batch(len(batch), elapsed, unit_s, most, worst_s)
        if start < len(compute) or (unit_s is not None and len(compute)):
            yield
    cache.blocks, cache.centers_W, cache.last_stats = kept, centers, stats
    t_weld = time.perf_counter()
    verts_idx, faces, colors, offsets_m = weld([kept[k] for k in keys])
    vertices_W = verts_idx * voxel + offsets_m
    if box is not None:
        vertices_W, faces, colors = crop(vertices_W, faces, colors, box)
    stats.surface_blocks = sum(1 for k in keys if len(kept[k].faces))
    stats.weld_s = time.perf_counter() - t_weld
    return MeshResult(
        vertices_W=vertices_W.astype(np.float32),
        faces=faces.astype(np.int32),
        colors=colors,
        extract_s=time.perf_counter() - t0,
        timings=stats.timings(),
    )


FIRST_BATCH_BLOCKS = 4
"""Blocks of the first batch of an extraction sized by time (``unit_s``)."""


def _next_batch(n: int, elapsed_s: float, unit_s: float, most: int, worst_s: float) -> int:
    """Blocks of the next batch for it to take about ``unit_s`` (at most 4x more or fewer, and
    no more than ``unit_s`` at the slowest seconds per block seen, ``worst_s``)."""
    target = 4 * n if elapsed_s <= 0 else int(n * unit_s / elapsed_s)
    target = min(4 * n, max(n // 4, target))
    if worst_s > 0:
        target = min(target, int(unit_s / worst_s))
    return max(1, min(most, target))


def _blocks_to_compute(
    cache: MeshCache,
    dirty: set[int],
    grid: mb.Grid,
    blocks: np.ndarray,
    centers: dict[int, np.ndarray],
    bank: Any,
    cfg: QueryConfig,
    box: np.ndarray | None,
    seen_fn: SeenFn | None,
) -> np.ndarray:
    """bool [m]: blocks not cached or within reach of a changed field."""
    key = (
        grid,
        None if box is None else box.tobytes(),
        cfg.mesh_min_iterations,
        cfg.knn,
        cfg.distance_factor,
        float(bank.radius_m),
        float(bank.truncation_m),
        seen_fn is not None,
        cfg.mesh_prior_first,
    )
    if cache.key != key:
        cache.clear()
        cache.key = key
    todo = np.array([tuple(int(v) for v in b) not in cache.blocks for b in blocks], bool)
    changed = dirty | (set(centers) ^ set(cache.centers_W))
    changed |= {
        i
        for i, c in centers.items()
        if i in cache.centers_W and not np.array_equal(c, cache.centers_W[i])
    }
    if todo.all():  # a first extraction (or after a clear): nothing to reuse
        return todo
    pts = [cache.centers_W[i] for i in changed if i in cache.centers_W]
    pts += [centers[i] for i in changed if i in centers]
    if pts and len(blocks):
        reach = float(bank.radius_m) + skip_distance_m(cfg)
        todo |= mb.blocks_near(grid, blocks, np.asarray(pts, np.float64), reach)
    return todo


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


def _compute_blocks(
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
    out: dict[tuple[int, int, int], Block] = {}
    if len(blocks) == 0:
        return out
    volumes = None
    t0 = time.perf_counter()
    if prior_first:
        masks, sub = cells if cells is not None else (None, None)
        volumes = prior_block_volumes(bank, index, cfg, grid, blocks, masks, sub)
    if volumes is not None:  # the prior on the whole lattice is cheaper than a coarse pass
        stats.fine_points += volumes.size
        t1 = time.perf_counter()
        for b, volume in zip(blocks, volumes, strict=True):
            out[tuple(int(v) for v in b)] = march(volume, b, grid)
        t2 = time.perf_counter()
        finish_blocks(bank, index, cfg, grid, out, seen_fn, prior_first)
        stats.evaluate_s += (t1 - t0) + (time.perf_counter() - t2)
        stats.march_s += t2 - t1
        return out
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
    t1 = time.perf_counter()
    for b, (volume, local) in zip(blocks, plans, strict=True):
        vals = fvals[start : start + len(local)]
        start += len(local)
        volume[local[:, 0], local[:, 1], local[:, 2]] = vals
        out[tuple(int(v) for v in b)] = march(volume, b, grid)
    t2 = time.perf_counter()
    finish_blocks(bank, index, cfg, grid, out, seen_fn, prior_first)
    stats.evaluate_s += (t1 - t0) + (time.perf_counter() - t2)
    stats.march_s += t2 - t1
    return out


def mesh_to_bytes(mesh: MeshResult, fmt: str = "ply") -> bytes:
    """Serialise a mesh as binary PLY or GLB (see ``mesh_weld.mesh_to_bytes``)."""
    from ngm_service.queries.mesh_weld import mesh_to_bytes as _to_bytes

    return _to_bytes(mesh, fmt)
