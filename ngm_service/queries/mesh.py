"""Mesh extraction: marching cubes over surface blocks only, welded, coloured, cached.

Steps: candidate blocks = blocks intersecting the spheres of the fields trained at least
``cfg.mesh_min_iterations`` steps (never the full bounding box); a coarse pass over them (one
blended query for all unique coarse samples) finds near-surface cells; the fine samples in those
cells are evaluated once each; marching cubes (scikit-image) per block; vertices are welded across
block seams by their lattice edge; colours come from a blended colour query. Block results are
kept in a ``MeshCache`` (``queries.mesh_cache``): marched again only near fields whose geometry
changed, refined again only near fields that trained, and a mesh can be asked for the blocks
changed since a map version only (a viewer's changed-region mesh).
"""

from __future__ import annotations

import time
from collections.abc import Generator
from typing import Any

import numpy as np
import torch

from ngm_service.core.types import MeshResult
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries import mesh_blocks as mb
from ngm_service.queries.blend import skip_distance_m
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh_cache import MeshCache, MeshStats
from ngm_service.queries.mesh_compute import SeenFn, compute_blocks
from ngm_service.queries.mesh_prior import (
    prior_margin_m,
    prior_surface_blocks,
)
from ngm_service.queries.mesh_weld import crop, finish_blocks, weld

__all__ = ["MeshCache", "MeshStats", "extract_mesh", "extract_mesh_steps", "mesh_to_bytes"]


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
    version: int = 0,
    since_version: int | None = None,
) -> Generator[None, None, MeshResult]:
    """:func:`extract_mesh` as a generator that yields after every ``cfg.mesh_blocks_per_step``
    blocks (the engine serves fast queries in between) and returns the ``MeshResult``.

    With ``unit_s``, the batches are sized from the ones before (the first holds
    ``FIRST_BATCH_BLOCKS``) to take about ``unit_s`` each, never more than
    ``cfg.mesh_blocks_per_step``, and the set-up (candidate blocks) and the weld are units of
    their own. Fields marked dirty while it runs stay dirty for the next extraction.
    ``version``: the map version the mesh reflects (recorded per changed block);
    ``since_version``: return only the blocks changed after it (``MeshResult.region_blocks``;
    the whole mesh when the cache cannot tell).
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
    if prior_first:
        dirty, trained, boxes = cache.take_changes(cfg.mesh_refine_steps)
    else:  # the network is the geometry: a trained field is a changed one, at once
        dirty, trained, boxes = cache.take_changes(1)
        dirty, trained = dirty | trained, set()
    todo = _blocks_to_compute(cache, dirty, grid, blocks, centers, bank, cfg, box, seen_fn, version)
    if len(boxes) and not todo.all():  # where fused keyframes changed the priors
        todo |= mb.blocks_meeting(grid, blocks, boxes, prior_margin_m(bank, grid))
    keys = [tuple(int(v) for v in b) for b in blocks]
    refine = _blocks_near(cache, trained, grid, blocks, centers, bank, cfg) & ~todo
    stats = MeshStats(candidate_blocks=len(blocks), computed_blocks=int(todo.sum()))
    stats.refined_blocks = int(refine.sum())
    stats.reused_blocks = stats.candidate_blocks - stats.computed_blocks - stats.refined_blocks
    stats.setup_s = time.perf_counter() - t0
    kept = {k: cache.blocks[k] for k, t in zip(keys, todo, strict=True) if not t}
    refining = [k for k, r in zip(keys, refine, strict=True) if r]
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
            compute_blocks(bank, sub_index, cfg, grid, batch, stats, seen_fn, prior_first, cells)
        )
        start += len(batch)
        if unit_s is not None:
            elapsed = time.perf_counter() - t0_batch
            worst_s = max(worst_s, elapsed / max(1, len(batch)))
            n = _next_batch(len(batch), elapsed, unit_s, most, worst_s)
        if start < len(compute) or (unit_s is not None and len(compute)):
            yield
    yield from _refine_blocks(bank, sub_index, cfg, grid, kept, refining, stats, unit_s)
    changed = {k for k, t in zip(keys, todo, strict=True) if t} | set(refining)
    cache.store(kept, changed, version)
    cache.centers_W, cache.last_stats = centers, stats
    region = None if since_version is None else cache.changed_since(since_version)
    return _result(kept, keys, region, grid, box, cache, stats, t0, version)


def _refine_blocks(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    grid: mb.Grid,
    kept: dict,
    refining: list,
    stats: MeshStats,
    unit_s: float | None,
) -> Generator[None, None, None]:
    """Refine and colour again the cached triangles of ``refining`` (their fields trained)
    into ``kept``, in batches of about ``unit_s``."""
    n, start = FIRST_BATCH_BLOCKS if unit_s is not None else len(refining), 0
    while start < len(refining):
        batch = {k: kept[k].refinable() for k in refining[start : start + n]}
        t0 = time.perf_counter()
        finish_blocks(bank, index, cfg, grid, batch, None, prior_first=True)
        elapsed = time.perf_counter() - t0
        stats.evaluate_s += elapsed
        kept.update(batch)
        start += len(batch)
        if unit_s is not None:
            n = _next_batch(len(batch), elapsed, unit_s, 1 << 30, elapsed / max(1, len(batch)))
            yield


def _result(
    kept: dict,
    keys: list,
    region: tuple[list, list] | None,
    grid: mb.Grid,
    box: np.ndarray | None,
    cache: MeshCache,
    stats: MeshStats,
    t0: float,
    version: int,
) -> MeshResult:
    """The welded mesh of every block, or of the blocks of ``region`` (changed, dropped)."""
    t_weld = time.perf_counter()
    if region is None:
        order = keys
        verts_idx, faces, colors, offsets_m, cache.weld_plan = weld(
            [kept[k] for k in order], cache.weld_plan
        )
        plan = cache.weld_plan
    else:
        order = sorted(region[0])
        verts_idx, faces, colors, offsets_m, plan = weld([kept[k] for k in order])
    vertices_W = verts_idx * grid.voxel_m + offsets_m
    origin = plan.face_block
    if box is not None:
        vertices_W, faces, colors, origin = crop(vertices_W, faces, colors, box, origin)
    stats.surface_blocks = sum(1 for k in keys if len(kept[k].faces))
    stats.weld_s = time.perf_counter() - t_weld
    extra: dict[str, Any] = {}
    if region is not None:
        blocks = np.asarray(sorted(set(region[0]) | set(region[1])), np.int64).reshape(-1, 3)
        with_faces = [k for k in order if len(kept[k].faces)]
        row = {k: i for i, k in enumerate(map(tuple, blocks.tolist()))}
        extra = {
            "region_blocks": blocks,
            "block_size_m": grid.block_m,
            "face_blocks": np.array([row[k] for k in with_faces], np.int32)[origin],
        }
    return MeshResult(
        vertices_W=vertices_W.astype(np.float32),
        faces=faces.astype(np.int32),
        colors=colors,
        extract_s=time.perf_counter() - t0,
        timings=stats.timings(),
        map_version=version,
        **extra,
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
    version: int = 0,
) -> np.ndarray:
    """bool [m]: blocks not cached or within reach of a changed field (a cache of other
    settings is cleared first, at ``version``)."""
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
        cache.clear(version)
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
    return todo | _blocks_near(cache, changed, grid, blocks, centers, bank, cfg)


def _blocks_near(
    cache: MeshCache,
    fields: set[int],
    grid: mb.Grid,
    blocks: np.ndarray,
    centers: dict[int, np.ndarray],
    bank: Any,
    cfg: QueryConfig,
) -> np.ndarray:
    """bool [m]: blocks within reach of ``fields`` (at their old and new centres)."""
    pts = [cache.centers_W[i] for i in fields if i in cache.centers_W]
    pts += [centers[i] for i in fields if i in centers]
    if not pts or not len(blocks):
        return np.zeros(len(blocks), bool)
    reach = float(bank.radius_m) + skip_distance_m(cfg)
    return mb.blocks_near(grid, blocks, np.asarray(pts, np.float64), reach)


def mesh_to_bytes(mesh: MeshResult, fmt: str = "ply") -> bytes:
    """Serialise a mesh as binary PLY or GLB (see ``mesh_weld.mesh_to_bytes``)."""
    from ngm_service.queries.mesh_weld import mesh_to_bytes as _to_bytes

    return _to_bytes(mesh, fmt)
