"""The worker loop: the one thread that owns the device and the map.

Each turn of the loop does, in this order:

1. every waiting fast query (SDF, status), each checked against its deadline;
2. the re-fusion of one field whose prior a graph update left stale (``map.prior_upkeep``;
   training waits for the last of them, ingest does not);
3. one unit of the current slow query (a tile of a rendered view, a batch of mesh blocks;
   each sized to take about ``slow_unit_s``), unless training has not yet had its share of
   the time since the last unit (``slow_share``: while training runs, slow units get at most
   that fraction of the worker's time, beyond their first ``slow_burst_s`` of work, during
   which training steps wait for them but every ``max_train_gap_s``); a slow query whose
   deadline passed, or whose caller stopped waiting, is dropped between two units (its
   future fails with DeadlineExceeded);
4. then one ingest command (keyframe, graph update, frame pose, save, reset), or else
5. one training step, except within ``query_grace_s`` of the last query (so that a client's
   back-to-back queries do not each wait for a step; training still runs at least every
   ``max_train_gap_s``). Continuous mode trains whenever there is data; lockstep mode runs
   the ``iterations_per_frame`` steps owed to the last keyframe, whose ack waits for them.

So a mesh or render advances by at most one unit per turn while ingest and training go on
between its units (they used to wait for the whole extraction), and training keeps at least
``1 - slow_share`` of its rate during the largest mesh or render (whose cost the engine bounds
before queueing it: ``max_render_cost``, ``max_mesh_cells``).

So a fast query waits for at most the units of one turn: a training step, a render tile
(``slow_unit_s``, at most ``render_chunk_pixels``) or one mesh unit. With
``concurrent_queries`` the fast lane is served by the engine's query thread instead
(``engine.query_thread``; big SDF queries in chunks, ``engine.sdf_chunks``) and a query waits
at most for a unit that holds the map lock: an ingest command, a render tile or mesh unit, a
chunk of a big SDF query, or the write-back of a training step (not the whole step). A mapper
with ``mesh_steps(voxel_size_m, bounds)`` (a generator that yields between block batches and
returns the ``MeshResult``) is meshed in those batches; otherwise ``mesh`` is one unit and its
duration is the bound.

This module holds the loop and its choices; ``worker_lanes`` takes the work from each lane and
``worker_execution`` runs a command (its future, the lockstep ack, the map events).
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from typing import Any

from ngm_service.core.errors import DeadlineExceeded, NotReady
from ngm_service.core.thread_priority import lower_thread_priority
from ngm_service.engine.commands import Command, Lanes, MapperLike
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.device_fault import DeviceFaultLatch
from ngm_service.engine.map_lock import MapLock
from ngm_service.engine.query_batch import answer_batch
from ngm_service.engine.sdf_chunks import SdfChunks
from ngm_service.engine.slow_jobs import SlowJob
from ngm_service.engine.warm_up import WarmUp
from ngm_service.engine.worker_execution import CommandExecution, EventCallback, Lockstep
from ngm_service.engine.worker_lanes import LaneService

__all__ = ["EventCallback", "Worker"]

logger = logging.getLogger(__name__)


class Worker(LaneService, CommandExecution):
    """Runs commands and training on the calling thread (the engine starts it on its own).

    Args:
        mapper: The map composition; touched by this worker only.
        lanes: Queues to serve.
        cfg: Scheduling settings.
        iterations_per_frame: Training steps per keyframe in lockstep mode.
        device: Name of the device the map lives on (for status).
        save: Writes a checkpoint of ``mapper.state_dict()``; returns its path.
        on_event: Called (on this thread) after every change of the map; must not block.
        map_lock: Held around every change of the map and every slow-query unit (shared with
            the query thread); None = a private lock.
        concurrent_queries: The fast lane is served by another thread (do not serve it here).
    """

    def __init__(
        self,
        mapper: MapperLike,
        lanes: Lanes,
        cfg: EngineConfig,
        *,
        iterations_per_frame: int,
        device: str = "cpu",
        save: Callable[[dict[str, Any]], str] | None = None,
        on_event: EventCallback | None = None,
        map_lock: MapLock | None = None,
        concurrent_queries: bool = False,
    ) -> None:
        self.mapper = mapper
        self.map_lock = map_lock or MapLock()
        self.concurrent_queries = concurrent_queries
        self._lanes = lanes
        self._cfg = cfg
        self._iterations_per_frame = iterations_per_frame
        self.device = device
        self.started_s = time.monotonic()
        self.warm_up = WarmUp(mapper, cfg.warm_up_max_s)
        """Background compiles since the start (the engine sets its estimate and record)."""
        self._save = save
        self.on_event = on_event
        self.faults = DeviceFaultLatch()
        """Tripped by the first device fault: the loop ends (``engine.device_fault``)."""
        self._slow: tuple[Command, SlowJob] | None = None
        self._slow_debt_s = 0.0  # slow-unit seconds not yet matched by training (time share)
        self._slow_work_s = 0.0  # seconds of work on the current slow job
        self._slow_units = 0
        self._repair_field_s = 0.02  # seconds of prior repair per field (running estimate)
        self._slow_blocked_s: float | None = None  # a slow job first waited for ingest then
        self._slow_started = (0.0, 0.0, 0.0)  # its queue_s, refusion_s and start time
        self.spheres: Any = None
        """The map's field spheres as of the last ingest command (``Mapper.field_spheres_W``;
        read by any thread)."""
        self._lockstep: Lockstep | None = None
        self._has_data = False
        self._last_event_s = 0.0
        self.iterations = 0
        self.step_times: deque[float] = deque(maxlen=256)
        self.last_step_s = 0.0
        self.version = mapper.map_version
        self._last_query_s = float("-inf")
        self._queries_running = 0
        self.started_perf_s = time.perf_counter()
        self.memory_warning: str | None = None
        """Set while device memory is above ``memory_high_water`` (read by any thread)."""

    @property
    def slow_in_progress(self) -> bool:
        """A mesh or render query has started and is not finished (any thread)."""
        return self._slow is not None

    def mark_has_data(self) -> None:
        """Allow training before the first keyframe (after a checkpoint was loaded)."""
        self._has_data = True

    # ---- the loop -------------------------------------------------------------------------

    def run(self, stop: threading.Event, drain: threading.Event) -> None:
        """Serve until ``stop`` is set; once ``drain`` is set, finish queued work, don't train.

        Args:
            stop: Ends the loop at the next turn.
            drain: Stop training; return when every queue is empty.
        """
        self.check_memory()
        self.refresh_spheres()
        lower_thread_priority(self._cfg.worker_niceness)
        self._start_warm_up()
        try:
            while not stop.is_set() and not self.faults.tripped:
                self._lanes.wake.clear()
                busy = self.turn(train=not drain.is_set())
                self.warm_up.poll()
                self.version = self.mapper.map_version
                if drain.is_set() and not busy:
                    return
                if not busy:
                    self._lanes.wake.wait(self.idle_wait_s())
        finally:  # a mesh or render cut short by the stop must not leave its client waiting
            self._abort_slow(NotReady("the service is shutting down"))

    def _start_warm_up(self) -> None:
        """Start the query and training compiles now, not at the first query or keyframe
        (never fatal: what did not compile runs eager)."""
        for name in ("warm_up_queries", "warm_up_training"):
            warm_up = getattr(self.mapper, name, None)
            if warm_up is None:
                continue
            try:
                warm_up()
            except Exception:  # queries and training run eager (or compile later) instead
                logger.exception("%s failed", name)

    def turn(self, *, train: bool = True) -> bool:
        """One turn of the loop (see the module doc).

        Args:
            train: Whether a training step may run (off while draining).

        Returns:
            True when any work was done.
        """
        busy = False if self.concurrent_queries else self._serve_fast()
        if busy:
            self.note_query()
        # the prior's repair after a graph update waits, as training does, while a mesh or
        # render a client waits for has its share of the worker
        repairing = (self._slow is None or self._train_due()) and self._upkeep_one()
        busy |= repairing
        if self._slow is None or self._slow_due(train):
            busy |= self._slow_unit()
        else:
            busy |= self._drop_if_given_up()
        if self._lockstep is None and not self._training_overdue(train) and self._ingest_one():
            return True
        if repairing:  # the map matches the graph again before training goes on (~1 s)
            return True
        if self._lockstep is not None and not train:
            self._finish_lockstep()
            return True
        if not train or self._holding_for_queries():
            return busy
        if self._slow is not None and not self._train_due():
            return busy  # the mesh or render a client waits for goes on first
        return self._train_one() or busy

    def _upkeep_one(self) -> bool:
        """Fuse a batch of fields' priors again (about ``engine.repair_unit_s`` of work) when
        a graph update left them stale (``map.prior_upkeep``)."""
        maintain = getattr(self.mapper, "maintain_prior", None)
        if maintain is None or not getattr(self.mapper, "prior_stale", 0):
            return False
        own_guard = getattr(self.mapper, "write_guard", None) is not None
        n = max(1, min(64, int(self._repair_unit_s() / max(self._repair_field_s, 1e-4))))
        try:
            with nullcontext() if own_guard else self.map_lock.write():
                t0 = time.perf_counter()
                done = maintain(n)
                if done:  # the fields of the next batch: about repair_unit_s of work
                    per = (time.perf_counter() - t0) / done
                    self._repair_field_s = 0.5 * (self._repair_field_s + per)
        except Exception:  # the stale field stays as it is; the map keeps serving
            logger.exception("prior re-fusion failed")
        return True

    def _repair_unit_s(self) -> float:
        """Target duration of the next repair batch: longer while a client's mesh or render
        waits for the repair to finish (``slow_waits_for_repair``)."""
        waited = self._cfg.slow_waits_for_repair and self._slow is None and self._lanes.slow.qsize()
        return self._cfg.repair_unit_waited_s if waited else self._cfg.repair_unit_s

    def _training_overdue(self, train: bool) -> bool:
        """Continuous mode: training has waited ``max_train_gap_s`` behind a busy ingest lane
        (without this, ingest arriving faster than it is applied would starve training)."""
        if not train or not self._has_data or self._cfg.mode != "continuous":
            return False
        last_step = self.step_times[-1] if self.step_times else self.started_perf_s
        return time.perf_counter() - last_step >= self._cfg.max_train_gap_s

    def note_query(self) -> None:
        """A query was served (starts the query grace; called by the query thread too)."""
        self._last_query_s = time.perf_counter()

    def execute_fast(self, cmd: Command) -> None:
        """Run an SDF or status query and resolve its future (the caller holds the map
        lock when queries run on another thread)."""
        with self._serving_query():
            self._execute(cmd, self._run_fast)

    def start_command(self, cmd: Command) -> bool:
        """Mark a command running (False: cancelled, or failed as expired while queued)."""
        return self._start(cmd)

    def execute_chunk(self, job: SdfChunks) -> bool:
        """Answer one chunk of a big SDF query started with ``start_command`` (the caller
        holds the map lock). A chunk does not hold training back (``query_grace_s`` is for
        interactive queries). Returns True once the query is resolved: answered, failed, or
        dropped because its deadline passed or its caller stopped waiting."""
        cmd = job.cmd
        if cmd.given_up():
            cmd.future.set_exception(
                DeadlineExceeded(
                    f"deadline passed after {job.done:,} of {job.total:,} points "
                    f"({job.work_s:.1f} s of work): the query was cancelled"
                )
            )
            return True
        try:
            finished = job.step(self.mapper)
        except Exception as exc:
            self._fail(cmd, exc)
            return True
        if finished:
            self.version = self.mapper.map_version
        return finished

    def execute_batch(self, cmds: list[Command]) -> None:
        """Answer SDF queries (without gradient) by one evaluation at their concatenated points
        (``engine.query_batch``); if it fails, each query runs on its own so that a failure
        reaches only the query that caused it."""
        if len(cmds) == 1:
            self.execute_fast(cmds[0])
            return
        with self._serving_query():
            try:
                live = [c for c in cmds if self._start(c)]
                if live:
                    run_one = functools.partial(self._execute_started, run=self._run_fast)
                    answer_batch(self.mapper, live, run_one)
                    self.version = self.mapper.map_version
            finally:
                for c in cmds:  # a bug must not leave a client waiting for ever
                    if c.future.running():
                        c.future.set_exception(RuntimeError("query batch failed"))

    @contextmanager
    def _serving_query(self) -> Iterator[None]:
        self._queries_running += 1  # no new training step starts meanwhile (see below)
        try:
            yield
        finally:
            self._queries_running -= 1
            self.note_query()

    def _holding_for_queries(self) -> bool:
        """Query grace: during a query (on the query thread) and right after one, wait for the
        next one instead of training, unless training has waited ``max_train_gap_s`` already
        (a step started now would take the CPU cores the query runs on)."""
        now = time.perf_counter()
        if not self._queries_running and now - self._last_query_s >= self._cfg.query_grace_s:
            return False
        last_step = self.step_times[-1] if self.step_times else self.started_perf_s
        return now - last_step < self._cfg.max_train_gap_s

    def idle_wait_s(self) -> float:
        """How long the loop may sleep when idle (shorter while a query grace runs out)."""
        grace_left = self._last_query_s + self._cfg.query_grace_s - time.perf_counter()
        if grace_left > 0:
            return min(self._cfg.idle_wait_s, grace_left)
        return self._cfg.idle_wait_s
