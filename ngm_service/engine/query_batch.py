"""SDF queries that wait together are answered by one blended evaluation.

Eight planners asking for 1,000 points each at full rate queue up behind one query thread.
Served one by one, each query pays the fixed cost of a query (neighbour search, a padded
encoding bucket, a few dozen small kernels: most of the ~6 ms of a 1,000-point query on a
2-core CPU) and then waits for all the others. Served together they share it: the points of
every SDF query waiting at that moment (without gradient, up to a point budget) go through one
evaluation and the answers are split back. Every point's answer is the same either way (the
blend is per point); only the float rounding of the batched MLP may differ (~1e-7).
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from typing import Any

import numpy as np

from ngm_service.core.types import SdfResult
from ngm_service.engine.commands import Command, QuerySdf

logger = logging.getLogger(__name__)


def point_count(cmd: Command) -> int | None:
    """Points of an SDF query that may share an evaluation, or None.

    Only numpy ``[N, 3]`` queries without gradient qualify (what the transport hands over);
    anything else runs on its own, where a malformed query fails only its own future.
    """
    if not isinstance(cmd, QuerySdf) or cmd.with_grad:
        return None
    p = cmd.p_W
    if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 3:
        return None
    return int(p.shape[0])


def take_batch(
    first: Command, lane: queue.Queue[Command], max_points: int
) -> tuple[list[Command], list[Command], Command | None]:
    """``first`` and the queries waiting in ``lane`` now that may join its evaluation.

    Looks at most at the commands queued when it is called (a steady stream cannot keep it
    scanning).

    Args:
        first: The command just taken from the lane.
        lane: The fast lane; the commands looked at are taken from it (none is dropped).
        max_points: Point budget of one evaluation (0 disables batching).

    Returns:
        ``(batch, others, carry)``: the commands of one evaluation (``[first]`` alone when it
        cannot share); the commands taken meanwhile that cannot share, to run on their own
        after it, in their order; and a query that would have overflowed the budget, to start
        the next batch (or None).
    """
    n_first = point_count(first)
    if max_points <= 0 or n_first is None or n_first > max_points:
        return [first], [], None
    batch: list[Command] = [first]
    others: list[Command] = []
    total = n_first
    for _ in range(lane.qsize()):
        try:
            cmd = lane.get_nowait()
        except queue.Empty:
            break
        n = point_count(cmd)
        if n is None or n > max_points:
            others.append(cmd)
        elif total + n > max_points:
            return batch, others, cmd
        else:
            batch.append(cmd)
            total += n
    return batch, others, None


def _points(cmd: Command) -> int:
    n = point_count(cmd)
    assert n is not None
    return n


def split_result(whole: SdfResult, cmds: list[QuerySdf]) -> list[SdfResult]:
    """The answers of ``cmds`` from the answer at their concatenated points."""
    out, start = [], 0
    for cmd in cmds:
        stop = start + _points(cmd)
        color = whole.color[start:stop] if cmd.with_color and whole.color is not None else None
        out.append(SdfResult(whole.sdf_m[start:stop], whole.observed[start:stop], None, color))
        start = stop
    return out


def concatenated_points(cmds: list[QuerySdf]) -> np.ndarray:
    """float32 ``[sum N, 3]`` points of the batch, in command order."""
    return np.concatenate([c.p_W for c in cmds], dtype=np.float32)  # [N, 3] by point_count


def answer_batch(mapper: Any, cmds: list[QuerySdf], run_one: Callable[[QuerySdf], None]) -> None:
    """Resolve the futures of started SDF queries (a batch of :func:`take_batch`) from one
    ``mapper.sdf`` at all their points.

    If the evaluation fails (or answers the wrong number of points), ``run_one`` answers each
    query on its own, so that an error reaches only the query that caused it.
    """
    try:
        pts = concatenated_points(cmds)
        whole = mapper.sdf(pts, with_color=any(c.with_color for c in cmds))
        if whole.sdf_m.shape[0] != pts.shape[0]:
            raise RuntimeError(f"{whole.sdf_m.shape[0]} answers for {pts.shape[0]} points")
        results = split_result(whole, cmds)
    except Exception as exc:  # find the culprit
        logger.debug("batched SDF evaluation failed (%s); answering one by one", exc)
        for c in cmds:
            run_one(c)
        return
    for c, result in zip(cmds, results, strict=True):
        c.future.set_result(result)
