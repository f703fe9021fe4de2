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

import queue
from collections.abc import Callable
from typing import Any

import numpy as np

from ngm_service.core.types import SdfResult
from ngm_service.engine.commands import Command, QuerySdf


def batchable(cmd: Command, max_points: int) -> bool:
    """Whether ``cmd`` may share an evaluation (an SDF query without gradient, small enough)."""
    return (
        isinstance(cmd, QuerySdf)
        and not cmd.with_grad
        and np.asarray(cmd.p_W).reshape(-1, 3).shape[0] <= max_points
    )


def take_batch(
    first: Command, lane: queue.Queue[Command], max_points: int
) -> tuple[list[Command], list[Command]]:
    """``first`` and the queries waiting in ``lane`` now that may join its evaluation.

    Args:
        first: The command just taken from the lane.
        lane: The fast lane; commands waiting in it are taken (none is left behind: those that
            cannot join come back in ``others``, in their order).
        max_points: Point budget of one evaluation (0 disables batching).

    Returns:
        ``(batch, others)``: the commands of one evaluation (``[first]`` alone when it cannot
        share), and the commands taken meanwhile that run on their own afterwards.
    """
    if max_points <= 0 or not batchable(first, max_points):
        return [first], []
    batch: list[Command] = [first]
    others: list[Command] = []
    total = _points(first)
    while total < max_points:
        try:
            cmd = lane.get_nowait()
        except queue.Empty:
            break
        if batchable(cmd, max_points - total):
            batch.append(cmd)
            total += _points(cmd)
        else:
            others.append(cmd)
            if batchable(cmd, max_points):  # too big for what is left: the budget is spent
                break
    return batch, others


def _points(cmd: Command) -> int:
    assert isinstance(cmd, QuerySdf)
    return int(np.asarray(cmd.p_W).reshape(-1, 3).shape[0])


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
    return np.concatenate([np.asarray(c.p_W, np.float32).reshape(-1, 3) for c in cmds])


def answer_batch(mapper: Any, cmds: list[Command], run_one: Callable[[Command], None]) -> None:
    """Resolve the futures of started SDF queries from one ``mapper.sdf`` at all their points.

    If the evaluation fails, ``run_one`` answers each query on its own, so that an error
    reaches only the query that caused it.
    """
    sdf_cmds = [c for c in cmds if isinstance(c, QuerySdf)]
    try:
        whole = mapper.sdf(
            concatenated_points(sdf_cmds), with_color=any(c.with_color for c in sdf_cmds)
        )
    except Exception:  # find the culprit
        for c in sdf_cmds:
            run_one(c)
        return
    for c, result in zip(sdf_cmds, split_result(whole, sdf_cmds), strict=True):
        c.future.set_result(result)
