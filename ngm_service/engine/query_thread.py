"""The query thread: answers SDF and status queries while the worker trains.

A training step takes ~0.1 s on a 2-core CPU, and a query served between steps would wait
for the step in progress. Here the fast lane is served by its own thread instead; it holds
the :class:`~ngm_service.engine.map_lock.MapLock` for each query, and the worker holds it only
for the parts of its work that change the map (the optimizer's write-back of a step, ingest,
graph updates, reset) or share its caches (the units of mesh and render queries). Torch
kernels release the GIL, so a query runs on the core that the step's Python code leaves free.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import TYPE_CHECKING

from ngm_service.engine.commands import Lanes
from ngm_service.engine.map_lock import MapLock

if TYPE_CHECKING:
    from ngm_service.engine.worker import Worker

logger = logging.getLogger(__name__)

_POLL_S = 0.05


class QueryThread:
    """Serves the fast lane on a thread of its own.

    Args:
        worker: Runs each query (``Worker.execute_fast``) and learns when queries arrive.
        lanes: The engine's queues (only ``fast`` is read).
        lock: Shared with the worker.
    """

    def __init__(self, worker: Worker, lanes: Lanes, lock: MapLock) -> None:
        self._worker = worker
        self._lanes = lanes
        self._lock = lock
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
        while not stop.is_set():
            try:
                cmd = self._lanes.fast.get(timeout=_POLL_S)
            except queue.Empty:
                if drain.is_set():
                    return
                continue
            try:
                with self._lock.query():
                    self._worker.execute_fast(cmd)
            except Exception:  # execute_fast resolves the future; this is a bug, keep serving
                logger.exception("query thread: unexpected failure")
