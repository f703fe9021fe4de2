"""The query thread: answers SDF and status queries while the worker trains.

A training step takes ~0.1 s on a 2-core CPU, and a query served between steps would wait
for the step in progress. Here the fast lane is served by its own thread instead; it holds
the :class:`~ngm_service.engine.map_lock.MapLock` for each query, and the worker holds it only
for the parts of its work that change the map (the optimizer's write-back of a step, ingest,
graph updates, reset) or share its caches (the units of mesh and render queries). Torch
kernels release the GIL, so a query runs on the core that the step's Python code leaves free.
SDF queries that wait together are answered by one evaluation (``engine.query_batch``).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from ngm_service.engine.commands import Command, Lanes
from ngm_service.engine.map_lock import MapLock
from ngm_service.engine.query_batch import take_batch

if TYPE_CHECKING:
    from ngm_service.engine.worker import Worker

logger = logging.getLogger(__name__)

_POLL_S = 0.05


class QueryThread:
    """Serves the fast lane on a thread of its own.

    Args:
        worker: Runs each query (``Worker.execute_fast``, or ``Worker.execute_batch`` for SDF
            queries that share an evaluation) and learns when queries arrive.
        lanes: The engine's queues (only ``fast`` is read).
        lock: Shared with the worker.
        batch_points: Point budget of one evaluation shared by waiting SDF queries
            (``engine.query_batch``; 0 serves them one by one).
    """

    def __init__(self, worker: Worker, lanes: Lanes, lock: MapLock, batch_points: int = 0) -> None:
        self._worker = worker
        self._lanes = lanes
        self._lock = lock
        self._batch_points = batch_points
        self._thread: threading.Thread | None = None

    def start(self, stop: threading.Event, drain: threading.Event) -> None:
        """Start serving until ``stop`` is set, or ``drain`` is set and the lane is empty."""
        self._thread = threading.Thread(
            target=self.run, args=(stop, drain), name="ngm-queries", daemon=True
        )
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        """Wait for the thread to end."""
        if self._thread is not None:
            self._thread.join(timeout_s)

    def run(self, stop: threading.Event, drain: threading.Event) -> None:
        """The loop (the thread's target)."""
        carry: Command | None = None  # a query taken from the lane that starts the next batch
        while carry is not None or not stop.is_set():
            if carry is None:
                try:
                    cmd = self._lanes.fast.get(timeout=_POLL_S)
                except queue.Empty:
                    if drain.is_set():
                        return
                    continue
            else:
                cmd, carry = carry, None
            try:
                batch, others, carry = take_batch(cmd, self._lanes.fast, self._batch_points)
            except Exception:  # a bug; never lose the command
                logger.exception("query thread: batching failed")
                batch, others, carry = [cmd], [], None
            self._serve(self._worker.execute_batch, batch)
            for other in others:
                self._serve(self._worker.execute_fast, other)

    def _serve(self, run: Callable[[Any], None], arg: Any) -> None:
        try:
            with self._lock.query():
                run(arg)
        except Exception:  # the worker resolves the futures; this is a bug, keep serving
            logger.exception("query thread: unexpected failure")
