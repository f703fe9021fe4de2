"""Big SDF queries answered in chunks, so that the small queries of other clients go first.

Four planners each asking for 4M points with gradients keep the query thread busy for tens of
seconds per query; served whole, a fifth client's 1,000-point query waits for all of them. The
query thread (``engine.query_thread``) instead runs a query of more than
``engine.query_chunk_points`` points as an :class:`SdfChunks`: one chunk at a time, each sized
to take about ``engine.query_unit_s`` (or 1.5x an evaluation's fixed cost where that is longer),
the queries that wait meanwhile first (shortest first) and the big queries in turn (round
robin); while small queries keep coming, the chunks get at most ``engine.query_bulk_share`` of
the thread's time, so that a small query more often than not finds the thread free. Every
point's answer is the one of a whole query at the map of its chunk (the map may train between
two chunks, as it does between the tiles of a render); a query whose deadline passes between
two chunks is dropped.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ngm_service.core.types import SdfResult
from ngm_service.engine.commands import Command, QuerySdf
from ngm_service.engine.slow_jobs import next_size

MIN_CHUNK_POINTS = 1024
"""Fewest points of a chunk (below that, a query's fixed cost dominates)."""
FIRST_CHUNK_POINTS = 4096
"""Points of a query's first chunk (the next ones are sized from its duration)."""
MAX_CHUNK_POINTS = 1 << 20
"""Most points of a chunk (memory of one evaluation)."""
GRAD_COST = 4
"""A point with gradient costs about this many without (measured: 16k points 46 vs 231 ms on
a loaded 2-core CPU): gradient queries are chunked from ``threshold / GRAD_COST`` points."""


def chunked(cmd: Command, threshold: int) -> bool:
    """Whether ``cmd`` is an SDF query of more than ``threshold`` numpy ``[N, 3]`` points
    (``threshold / GRAD_COST`` with gradients; anything malformed runs whole, where the mapper
    refuses it)."""
    if not isinstance(cmd, QuerySdf):
        return False
    p = cmd.p_W
    if not (isinstance(p, np.ndarray) and p.ndim == 2 and p.shape[1] == 3):
        return False
    return len(p) > (threshold // GRAD_COST if cmd.with_grad else threshold)


class SdfChunks:
    """A started big SDF query and how far it got.

    Args:
        cmd: The query (its future is running).
        unit_s: Target duration of each chunk (the next ones are sized from the last one).
        first_points: Points of the first chunk.
    """

    def __init__(
        self, cmd: QuerySdf, unit_s: float, first_points: int = FIRST_CHUNK_POINTS
    ) -> None:
        self.cmd = cmd
        self.total = len(cmd.p_W)
        self.done = 0
        self.size = max(MIN_CHUNK_POINTS, first_points)
        self.unit_s = unit_s
        self.chunks = 0
        self.work_s = 0.0
        self.floor_s = float("inf")
        """The shortest chunk so far: about the fixed cost of an evaluation (a gradient query
        pads its points to a bucket: ~55 ms for 256 points or 4,096 on a 2-core CPU)."""
        self._parts: list[SdfResult] = []

    def _next_size(self, n: int, elapsed_s: float) -> int:
        """Points of the next chunk: about ``unit_s``, or 1.5x the fixed cost where that is
        longer (time = fixed cost + n x cost per point; smaller chunks would take as long)."""
        self.floor_s = min(self.floor_s, elapsed_s)
        budget_s = max(self.unit_s, 1.5 * self.floor_s)
        per_point_s = (elapsed_s - self.floor_s) / n
        if per_point_s <= 0:  # no larger chunk measured yet
            return next_size(n, elapsed_s, budget_s, MIN_CHUNK_POINTS, MAX_CHUNK_POINTS)
        target = int((budget_s - self.floor_s) / per_point_s)
        target = min(max(target, n // 4), 4 * n)
        return max(MIN_CHUNK_POINTS, min(MAX_CHUNK_POINTS, target))

    def step(self, mapper: Any) -> bool:
        """Answer the next chunk (the caller holds the map lock); on the last one, resolve the
        future. Exceptions propagate (the caller fails the future).

        Returns:
            True once the query is answered.
        """
        cmd = self.cmd
        stop = min(self.total, self.done + self.size)
        t0 = time.perf_counter()
        part = mapper.sdf(
            cmd.p_W[self.done : stop], with_grad=cmd.with_grad, with_color=cmd.with_color
        )
        elapsed = time.perf_counter() - t0
        self.work_s += elapsed
        self.chunks += 1
        self._parts.append(part)
        self.size = self._next_size(stop - self.done, elapsed)
        self.done = stop
        if self.done < self.total:
            return False
        cmd.future.set_result(_concat(self._parts))
        self._parts = []
        return True


def _concat(parts: list[SdfResult]) -> SdfResult:
    def cat(name: str) -> np.ndarray | None:
        arrays = [getattr(p, name) for p in parts]
        return None if any(a is None for a in arrays) else np.concatenate(arrays, axis=0)

    sdf_m, observed = cat("sdf_m"), cat("observed")
    assert sdf_m is not None and observed is not None
    return SdfResult(sdf_m=sdf_m, observed=observed, grad=cat("grad"), color=cat("color"))
