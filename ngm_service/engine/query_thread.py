"""The query thread: answers SDF and status queries while the worker trains.

A training step takes ~0.1 s on a 2-core CPU, and a query served between steps would wait
for the step in progress. Here the fast lane is served by its own thread instead; it holds
the :class:`~ngm_service.engine.map_lock.MapLock` for each query, and the worker holds it only
for the parts of its work that change the map (the optimizer's write-back of a step, ingest,
graph updates, reset) or share its caches (the units of mesh and render queries). Torch
kernels release the GIL, so a query runs on the core that the step's Python code leaves free.
SDF queries that wait together are answered by one evaluation (``engine.query_batch``); a big
SDF query is answered in chunks, with the queries that arrive meanwhile served before its next
chunk and several big ones in turn (``engine.sdf_chunks``), so that no client's query waits for
another client's 4M points.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from ngm_service.core.errors import NotReady
from ngm_service.engine.commands import Command, Lanes, QuerySdf
from ngm_service.engine.map_lock import MapLock
from ngm_service.engine.query_batch import take_batch
from ngm_service.engine.sdf_chunks import SdfChunks, chunked

if TYPE_CHECKING:
    from ngm_service.engine.worker import Worker

logger = logging.getLogger(__name__)

_POLL_S = 0.05
INTERACTIVE_S = 1.0
"""Small queries served within this many seconds make the chunks of big ones leave room."""


class QueryThread:
    """Serves the fast lane on a thread of its own.

    Args:
        worker: Runs each query (``Worker.execute_fast``, or ``Worker.execute_batch`` for SDF
            queries that share an evaluation, ``Worker.execute_chunk`` for a chunk of a big
            one) and learns when queries arrive.
        lanes: The engine's queues (only ``fast`` is read).
        lock: Shared with the worker.
        batch_points: Point budget of one evaluation shared by waiting SDF queries
            (``engine.query_batch``; 0 serves them one by one).
        chunk_points: SDF queries of more points are answered in chunks between the others
            (``engine.sdf_chunks``; 0: every query whole).
        unit_s: Target duration of one chunk.
        bulk_share: While small queries keep coming (one within ``INTERACTIVE_S``), chunks
            get at most this fraction of the thread's time.
    """

    def __init__(
        self,
        worker: Worker,
        lanes: Lanes,
        lock: MapLock,
        batch_points: int = 0,
        chunk_points: int = 0,
        unit_s: float = 0.02,
        bulk_share: float = 1.0,
    ) -> None:
        self._worker = worker
        self._lanes = lanes
        self._lock = lock
        self._batch_points = batch_points
        self._chunk_points = chunk_points
        self._unit_s = unit_s
        self._bulk_share = bulk_share
        self._jobs: deque[SdfChunks] = deque()
        self._chunk_running: SdfChunks | None = None  # taken from _jobs for its next chunk
        self._last_small_s = float("-inf")  # when a query was last served whole
        self._chunk_due_s = float("-inf")  # the next chunk waits for small queries till then
        self._thread: threading.Thread | None = None

    @classmethod
    def from_config(cls, worker: Worker, lanes: Lanes, lock: MapLock, cfg: Any) -> QueryThread:
        """The query thread of an engine with ``EngineConfig`` ``cfg``."""
        return cls(worker, lanes, lock, cfg.query_batch_points, cfg.query_chunk_points,
                   cfg.query_unit_s, cfg.query_bulk_share)  # fmt: skip

    @property
    def chunked_in_progress(self) -> int:
        """Big SDF queries started and not answered yet (any thread)."""
        return len(self._jobs) + (self._chunk_running is not None)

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
        """The loop (the thread's target): every query waiting now (a big one is started as
        chunks), then one chunk of the big query whose turn it is."""
        try:
            self._loop(stop, drain)
        finally:  # the engine stops: a big query cut short must not leave its client waiting
            while self._jobs:
                job = self._jobs.popleft()
                if not job.cmd.future.done():
                    job.cmd.future.set_exception(NotReady("the service is shutting down"))

    def _loop(self, stop: threading.Event, drain: threading.Event) -> None:
        carry: Command | None = None  # a query taken from the lane that starts the next batch
        while carry is not None or not stop.is_set():
            if carry is None:
                try:
                    if not self._jobs:
                        cmd = self._lanes.fast.get(timeout=_POLL_S)
                    elif (wait_s := self._bulk_wait_s()) > 0:  # room for small queries
                        cmd = self._lanes.fast.get(timeout=wait_s)
                    else:  # a chunk is due once the lane is empty
                        cmd = self._lanes.fast.get_nowait()
                except queue.Empty:
                    if self._jobs:
                        self._next_chunk()
                    elif drain.is_set():
                        return
                    continue
            else:
                cmd, carry = carry, None
            if self._big(cmd):
                self._start_job(cmd)
                continue  # serve the other waiting queries before its first chunk
            try:
                batch, others, carry = take_batch(cmd, self._lanes.fast, self._batch_points)
            except Exception:  # a bug; never lose the command
                logger.exception("query thread: batching failed")
                batch, others, carry = [cmd], [], None
            self._serve(self._worker.execute_batch, batch)
            for other in others:
                if self._big(other):
                    self._start_job(other)
                else:
                    self._serve(self._worker.execute_fast, other)
            self._last_small_s = time.monotonic()

    def _bulk_wait_s(self) -> float:
        """How long the next chunk waits for small queries (the bulk share)."""
        now = time.monotonic()
        if self._bulk_share >= 1 or now - self._last_small_s > INTERACTIVE_S:
            return 0.0
        return self._chunk_due_s - now

    def _big(self, cmd: Command) -> bool:
        return self._chunk_points > 0 and chunked(cmd, self._chunk_points)

    def _start_job(self, cmd: Command) -> None:
        if self._worker.start_command(cmd):
            assert isinstance(cmd, QuerySdf)
            self._jobs.append(SdfChunks(cmd, self._unit_s))

    def _next_chunk(self) -> None:
        """One chunk of the first big query, which then goes to the back (round robin)."""
        job = self._chunk_running = self._jobs.popleft()
        try:
            with self._lock.query():
                t0 = time.monotonic()
                finished = self._worker.execute_chunk(job)
                end = time.monotonic()
                share = self._bulk_share
                self._chunk_due_s = end + (end - t0) * (1.0 - share) / share
        except Exception:  # the worker resolves the future; this is a bug, keep serving
            logger.exception("query thread: unexpected failure")
            finished = True
            if not job.cmd.future.done():
                job.cmd.future.set_exception(RuntimeError("chunked SDF query failed"))
        if not finished:
            self._jobs.append(job)
        self._chunk_running = None

    def _serve(self, run: Callable[[Any], None], arg: Any) -> None:
        try:
            with self._lock.query():
                run(arg)
        except Exception:  # the worker resolves the futures; this is a bug, keep serving
            logger.exception("query thread: unexpected failure")
