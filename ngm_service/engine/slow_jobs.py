"""Mesh and render queries cut into units, so that the worker serves other work between them."""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import replace
from typing import Any

import numpy as np

from ngm_service.core.types import RenderResult
from ngm_service.engine.commands import Command, ExtractMesh, MapperLike, RenderView

SlowJob = Generator[None, None, Any]
"""Yields between units of work; returns the query's result."""


def slow_job(mapper: MapperLike, cmd: Command, render_chunk_pixels: int) -> SlowJob:
    """The units of a mesh or render query.

    A mapper with ``mesh_steps(voxel_size_m, bounds)`` (a generator that yields between block
    batches and returns the ``MeshResult``) is meshed in those batches; otherwise ``mesh`` is
    one unit. A view is rendered in bands of about ``render_chunk_pixels`` pixels.

    Raises:
        TypeError: ``cmd`` is neither ``ExtractMesh`` nor ``RenderView``.
    """
    if isinstance(cmd, ExtractMesh):
        steps = getattr(mapper, "mesh_steps", None)
        if steps is not None:  # a mapper that meshes in block batches, yielding between
            return steps(cmd.voxel_size_m, cmd.bounds)
        return _one_unit(lambda: mapper.mesh(cmd.voxel_size_m, cmd.bounds))
    if isinstance(cmd, RenderView):
        return _render_bands(mapper, cmd, render_chunk_pixels)
    raise TypeError(f"not a slow command: {type(cmd).__name__}")


def _render_bands(mapper: MapperLike, cmd: RenderView, chunk_pixels: int) -> SlowJob:
    # A pinhole band of rows [v0, v0 + h) is the same camera with cy shifted by v0: exact.
    K = cmd.intrinsics
    rows = max(1, min(K.height, chunk_pixels // max(1, K.width)))
    parts: list[RenderResult] = []
    for v0 in range(0, K.height, rows):
        if parts:
            yield  # serve waiting fast queries between two bands
        band = replace(K, cy=K.cy - v0, height=min(rows, K.height - v0))
        parts.append(mapper.render(cmd.T_W_C, band))
    return _stack_bands(parts)


def _one_unit(fn: Callable[[], Any]) -> SlowJob:
    return fn()
    yield  # unreachable: makes this a generator that finishes in one unit


def _stack_bands(parts: list[RenderResult]) -> RenderResult:
    def cat(name: str) -> np.ndarray | None:
        arrays = [getattr(p, name) for p in parts]
        return None if any(a is None for a in arrays) else np.concatenate(arrays, axis=0)

    return RenderResult(rgb=cat("rgb"), depth_m=cat("depth_m"), normals_W=cat("normals_W"))
