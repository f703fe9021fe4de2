"""Mesh and render queries cut into units, so that the worker serves other work between them;
and the cost bound that a mesh or render query must pass before it is queued or started.

A unit holds the map lock, so it is kept short: a render is drawn in tiles (whole rows, or a
part of one row when a row alone costs more) sized from the tiles before it to take about
``engine.slow_unit_s`` (never below ``MIN_TILE_PIXELS``, whose fixed cost may take longer); a
mapper whose ``mesh_steps`` takes ``unit_s`` sizes its block batches the same way.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Generator
from dataclasses import replace
from typing import Any

import numpy as np

from ngm_service.core.errors import InvalidInput
from ngm_service.core.types import RenderResult
from ngm_service.engine.commands import Command, ExtractMesh, MapperLike, RenderView
from ngm_service.engine.config import EngineConfig

SlowJob = Generator[None, None, Any]
"""Yields between units of work; returns the query's result."""

Spheres = tuple[np.ndarray, float]
"""The map's field spheres: float64 ``[F, 3]`` world centres and their radius (metres)."""

COVER_CELLS_PER_RADIUS = 2
"""The space a mesh may cover is counted in cubes of radius / this edge: those that meet a
field sphere (a few ms for a thousand fields; an overestimate by at most one cube's
diagonal around the spheres)."""

MIN_TILE_PIXELS = 256
"""Pixels of a render's first and smallest tile: a render call has a fixed cost (the normals'
gradient pads its points to a bucket: ~90 ms for 16 pixels or 256 on a loaded 2-core CPU), so
smaller tiles would take as long and do less."""


def next_size(
    n: int, elapsed_s: float, unit_s: float, lo: int, hi: int, worst_s: float = 0.0
) -> int:
    """How many items (pixels, points) the next unit should hold for it to take ``unit_s``,
    from ``n`` items that took ``elapsed_s``: at most 4x more or fewer, within ``[lo, hi]``,
    and no more than ``unit_s`` at the slowest rate seen (``worst_s`` per item), so that a cheap
    region (rays that miss the map) does not grow a unit that the next, costly region would
    make last seconds."""
    if elapsed_s <= 0:
        target = 4 * n
    else:
        target = int(n * unit_s / elapsed_s)
    target = min(max(target, n // 4), 4 * n)
    if worst_s > 0:
        target = min(target, int(unit_s / worst_s))
    return max(lo, min(hi, target))


def slow_job(
    mapper: MapperLike, cmd: Command, render_chunk_pixels: int, unit_s: float | None = None
) -> SlowJob:
    """The units of a mesh or render query.

    A mapper with ``mesh_steps(voxel_size_m, bounds)`` (a generator that yields between block
    batches and returns the ``MeshResult``; with a ``unit_s`` keyword it sizes its batches to
    take about that long) is meshed in those batches; otherwise ``mesh`` is one unit. A view is
    rendered in tiles of at most ``render_chunk_pixels`` pixels, each sized to take about
    ``unit_s`` (None: always ``render_chunk_pixels``).

    Raises:
        TypeError: ``cmd`` is neither ``ExtractMesh`` nor ``RenderView``.
    """
    if isinstance(cmd, ExtractMesh):
        steps = getattr(mapper, "mesh_steps", None)
        if steps is not None:  # a mapper that meshes in block batches, yielding between
            kw: dict[str, Any] = (
                {"unit_s": unit_s} if unit_s is not None and _takes(steps, "unit_s") else {}
            )
            if cmd.since_version is not None:
                kw["since_version"] = cmd.since_version
            return steps(cmd.voxel_size_m, cmd.bounds, **kw)
        return _one_unit(lambda: mapper.mesh(cmd.voxel_size_m, cmd.bounds))
    if isinstance(cmd, RenderView):
        return _render_tiles(mapper, cmd, render_chunk_pixels, unit_s)
    raise TypeError(f"not a slow command: {type(cmd).__name__}")


def _takes(fn: Callable[..., Any], name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


# ---- cost bound ---------------------------------------------------------------------------


def render_samples_per_ray(mapper: Any) -> int:
    """Samples the mapper evaluates for one rendered pixel (1 when it does not say)."""
    fn = getattr(mapper, "render_samples_per_ray", None)
    return max(1, int(fn())) if callable(fn) else 1


def covered_volume_m3(spheres: Spheres | None, bounds: Any = None) -> float:
    """Volume (m^3) of the space within reach of the map's fields (cubes of edge radius /
    ``COVER_CELLS_PER_RADIUS`` that meet a field sphere) and within ``bounds`` (None: all):
    what a mesh of those bounds may have to search. 0 for a map without fields.

    ~0.4 s for 10,000 fields on a loaded 2-core CPU; the last answer is kept (the engine asks
    at submit and again when the mesh starts, for the same spheres unless the map changed)."""
    if spheres is None or len(spheres[0]) == 0:
        return 0.0
    key = (id(spheres[0]), len(spheres[0]), float(spheres[1]), repr(bounds))
    cached = _COVER_CACHE[0]
    if cached is not None and cached[0] == key:
        return cached[1]
    value = _covered_volume(np.asarray(spheres[0], np.float64), float(spheres[1]), bounds)
    _COVER_CACHE[0] = (key, value, spheres)  # holds the spheres: their id stays theirs
    return value


_COVER_CACHE: list[tuple[Any, float, Spheres] | None] = [None]


def _covered_volume(centers: np.ndarray, radius: float, bounds: Any) -> float:
    centers = centers.reshape(-1, 3)
    cell = radius / COVER_CELLS_PER_RADIUS
    span = np.arange(2 * COVER_CELLS_PER_RADIUS + 2)
    offs = np.stack(np.meshgrid(span, span, span, indexing="ij"), -1).reshape(-1, 3)
    base = np.floor((centers - radius) / cell).astype(np.int64)
    lo_idx = base.min(0)
    extent = base.max(0) - lo_idx + len(span)
    keys = []
    for start in range(0, len(centers), 4096):  # bounds the memory: 4096 x 216 cubes
        c = centers[start : start + 4096, None, :]
        idx = base[start : start + 4096, None, :] + offs[None]
        gap = np.maximum(0.0, np.maximum(idx * cell - c, c - (idx + 1) * cell))
        meet = idx[(gap**2).sum(-1) < radius**2] - lo_idx
        keys.append((meet[:, 0] * extent[1] + meet[:, 1]) * extent[2] + meet[:, 2])
    flat = np.unique(np.concatenate(keys))
    cubes = np.stack(np.unravel_index(flat, tuple(int(e) for e in extent)), 1) + lo_idx
    if bounds is None:
        return float(len(cubes)) * cell**3
    lo = np.maximum(cubes * cell, np.asarray(bounds[0], np.float64))
    hi = np.minimum((cubes + 1) * cell, np.asarray(bounds[1], np.float64))
    return float(np.prod(np.clip(hi - lo, 0.0, None), axis=1).sum())


def mesh_cells(cmd: ExtractMesh, spheres: Spheres | None) -> float:
    """Voxels of a mesh query: the volume within reach of the map's fields and within its
    bounds (all of it without bounds; ``covered_volume_m3``) over ``voxel_size_m``^3."""
    return covered_volume_m3(spheres, cmd.bounds) / float(cmd.voxel_size_m) ** 3


def check_cost(mapper: Any, cmd: Command, cfg: EngineConfig, spheres: Spheres | None) -> None:
    """Refuse a mesh or render query whose work exceeds the engine's bound.

    Args:
        mapper: The map (its samples per rendered ray).
        cmd: Any command; only ``RenderView`` and ``ExtractMesh`` are checked.
        cfg: ``max_render_cost`` and ``max_mesh_cells``.
        spheres: The map's field spheres (``Mapper.field_spheres_W``), None without fields.

    Raises:
        InvalidInput: Naming the request field, the cost and the limit.
    """
    if isinstance(cmd, RenderView):
        K = cmd.intrinsics
        per_ray = render_samples_per_ray(mapper)
        cost = K.width * K.height * per_ray
        if cost > cfg.max_render_cost:
            raise InvalidInput(
                f"intrinsics: a {K.width}x{K.height} render costs {cost:,} pixel-samples "
                f"({per_ray} per pixel), over this service's limit of {cfg.max_render_cost:,} "
                "(engine.max_render_cost); render fewer pixels"
            )
    elif isinstance(cmd, ExtractMesh):
        volume = covered_volume_m3(spheres, cmd.bounds)
        cells = volume / float(cmd.voxel_size_m) ** 3
        if cells > cfg.max_mesh_cells:
            if cmd.bounds is None:
                name, what = "voxel_size_m", "the space within reach of the map's fields"
            else:
                name, what = "voxel_size_m, bounds", "the bounds within reach of the map's fields"
            raise InvalidInput(
                f"{name}: a {cmd.voxel_size_m:g} m mesh of {what} ({volume:.4g} m^3) is "
                f"{cells:.3g} voxels, over this service's limit of {cfg.max_mesh_cells:,} "
                "(engine.max_mesh_cells); use a larger voxel or smaller bounds"
            )


# ---- units --------------------------------------------------------------------------------


def _render_tiles(
    mapper: MapperLike, cmd: RenderView, max_pixels: int, unit_s: float | None
) -> SlowJob:
    # A pinhole tile of rows [v0, v0 + h) and columns [u0, u0 + w) is the same camera with
    # (cx, cy) shifted by (u0, v0): exact.
    K = cmd.intrinsics
    W, H = K.width, K.height
    total = W * H
    pixels = min(max_pixels, MIN_TILE_PIXELS) if unit_s is not None else max_pixels
    images: dict[str, np.ndarray | None] | None = None
    done, worst_s = 0, 0.0  # the slowest seconds per pixel of a tile so far
    while done < total:
        if images is not None:
            yield  # serve waiting queries, ingest and training between two tiles
        v0, u0 = divmod(done, W)
        if u0 == 0 and pixels >= W:  # whole rows
            rows, cols = min(pixels // W, H - v0), W
        else:  # a part of one row
            rows, cols = 1, min(pixels, W - u0)
        tile = replace(K, cx=K.cx - u0, cy=K.cy - v0, width=cols, height=rows)
        t0 = time.perf_counter()
        part = mapper.render(cmd.T_W_C, tile)
        elapsed = time.perf_counter() - t0
        if images is None:
            images = {name: _canvas(getattr(part, name), H, W) for name in _IMAGES}
        for name in _IMAGES:
            canvas, arr = images[name], getattr(part, name)
            if canvas is not None and arr is not None:
                canvas[v0 : v0 + rows, u0 : u0 + cols] = arr
            elif canvas is not None:  # a tile without an image the first one had
                images[name] = None
        done += rows * cols
        if unit_s is not None:
            worst_s = max(worst_s, elapsed / (rows * cols))
            lo = min(MIN_TILE_PIXELS, max_pixels)
            pixels = next_size(rows * cols, elapsed, unit_s, lo, max_pixels, worst_s)
    assert images is not None  # total >= 1
    return RenderResult(rgb=images["rgb"], depth_m=images["depth_m"], normals_W=images["normals_W"])


_IMAGES = ("rgb", "depth_m", "normals_W")


def _canvas(first: np.ndarray | None, h: int, w: int) -> np.ndarray | None:
    if first is None:
        return None
    return np.zeros((h, w, *first.shape[2:]), first.dtype)


def _one_unit(fn: Callable[[], Any]) -> SlowJob:
    return fn()
    yield  # unreachable: makes this a generator that finishes in one unit
