"""The worker loop: the one thread that owns the device and the map.

Each turn of the loop does, in this order:

1. every waiting fast query (SDF, status), each checked against its deadline;
2. the re-fusion of one field whose prior a graph update left stale (``map.prior_upkeep``;
   training waits for the last of them, ingest does not);
3. one unit of the current slow query (a band of a rendered view, a mesh extraction);
4. then one ingest command (keyframe, graph update, frame pose, save, reset), or else
5. one training step, except within ``query_grace_s`` of the last query (so that a client's
   back-to-back queries do not each wait for a step; training still runs at least every
   ``max_train_gap_s``). Continuous mode trains whenever there is data; lockstep mode runs
   the ``iterations_per_frame`` steps owed to the last keyframe, whose ack waits for them.

So a mesh or render advances by one unit per turn while ingest and training go on between its
units (they used to wait for the whole extraction).

So a fast query waits for at most the units of one turn: a training step, a render band
(``render_chunk_pixels``) or one mesh unit. With ``concurrent_queries`` the fast lane is served
by the engine's query thread instead (``engine.query_thread``) and a query waits at most for a
unit that holds the map lock: an ingest command, a render band or mesh unit, or the write-back
of a training step (not the whole step). A mapper with ``mesh_steps(voxel_size_m, bounds)``
(a generator that yields between block batches and returns the ``MeshResult``) is meshed in
those batches; otherwise ``mesh`` is one unit and its duration is the bound.
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any

from ngm_service.core.errors import DeadlineExceeded, NotReady
from ngm_service.core.thread_priority import lower_thread_priority
from ngm_service.engine.commands import (
    ApplyGraphUpdate,
    Command,
    EngineEvent,
    EngineStatus,
    IngestKeyframe,
    Lanes,
    MapperLike,
    QuerySdf,
    ResetMap,
    SaveMap,
    SetFramePose,
    device_memory_mb,
)
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.map_lock import MapLock
from ngm_service.engine.query_batch import answer_batch
from ngm_service.engine.slow_jobs import SlowJob, slow_job

logger = logging.getLogger(__name__)

EventCallback = Callable[[EngineEvent], None]


@dataclass
class _Lockstep:
    """A keyframe whose ack waits for the training steps it is owed."""

    command: Command
    result: Any
    steps_left: int


class Worker:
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
        self._save = save
        self.on_event = on_event
        self._slow: tuple[Command, SlowJob] | None = None
        self._lockstep: _Lockstep | None = None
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
        lower_thread_priority(self._cfg.worker_niceness)
        self._start_warm_up()
        while not stop.is_set():
            self._lanes.wake.clear()
            busy = self.turn(train=not drain.is_set())
            self.version = self.mapper.map_version
            if drain.is_set() and not busy:
                return
            if not busy:
                self._lanes.wake.wait(self.idle_wait_s())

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

    @property
    def warming(self) -> bool:
        """Background compiles started at start still run (at most ``engine.warm_up_max_s``
        after the start: a compile that hangs must not keep the service unready)."""
        if time.monotonic() - self.started_s > self._cfg.warm_up_max_s:
            return False
        return bool(getattr(self.mapper, "warming", False))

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
        repairing = self._upkeep_one()
        busy |= repairing | self._slow_unit()
        if self._lockstep is None and not self._training_overdue(train) and self._ingest_one():
            return True
        if repairing:  # the map matches the graph again before training goes on (~1 s)
            return True
        if self._lockstep is not None and not train:
            self._finish_lockstep()
            return True
        if not train or self._holding_for_queries():
            return busy
        return self._train_one() or busy

    def _upkeep_one(self) -> bool:
        """Fuse one field's prior again when a graph update left it stale (the map then
        matches the graph within a few turns; see ``map.prior_upkeep``)."""
        maintain = getattr(self.mapper, "maintain_prior", None)
        if maintain is None or not getattr(self.mapper, "prior_stale", 0):
            return False
        own_guard = getattr(self.mapper, "write_guard", None) is not None
        try:
            with nullcontext() if own_guard else self.map_lock.write():
                maintain(1)
        except Exception:  # the stale field stays as it is; the map keeps serving
            logger.exception("prior re-fusion failed")
        return True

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

    # ---- lanes ----------------------------------------------------------------------------

    def _serve_fast(self) -> bool:
        """Serve the queries queued now (not those arriving meanwhile: under a continuous
        stream of queries the turn must end so that ingest and training get their share)."""
        served = False
        for _ in range(max(1, self._lanes.fast.qsize())):
            try:
                cmd = self._lanes.fast.get_nowait()
            except queue.Empty:
                return served
            served = True
            self._execute(cmd, self._run_fast)
        return served

    def _slow_unit(self) -> bool:
        if self._slow is None:
            if self._lanes.ingest.qsize() or getattr(self.mapper, "prior_stale", 0):
                # read your writes: a mesh or render starts once the keyframes and graph
                # updates acknowledged before it are in the map (ingest drains in ~0.1 s
                # each), and the priors a graph update left stale are fused again (~20 ms each)
                return False
            try:
                cmd = self._lanes.slow.get_nowait()
            except queue.Empty:
                return False
            if not self._start(cmd):
                return True
            self._slow = (cmd, slow_job(self.mapper, cmd, self._cfg.render_chunk_pixels))
        cmd, job = self._slow
        try:
            with self.map_lock.write():
                next(job)
        except StopIteration as done:
            self._slow = None
            self.version = self.mapper.map_version
            cmd.future.set_result(done.value)
        except Exception as exc:  # the future carries it to the transport
            self._slow = None
            cmd.future.set_exception(exc)
        return True

    def _ingest_one(self) -> bool:
        frame = self._lanes.take_frame()
        if frame is not None:
            with self.map_lock.write():
                self._execute(frame, self._run_ingest)
        try:
            cmd = self._lanes.ingest.get_nowait()
        except queue.Empty:
            return frame is not None
        # A mapper with a write guard holds the lock itself, only around the short changes of
        # a keyframe's ingest (its back-projection and field planning take longer).
        own_guard = isinstance(cmd, IngestKeyframe) and getattr(self.mapper, "write_guard", None)
        with nullcontext() if own_guard else self.map_lock.write():
            self._execute(cmd, self._run_ingest)
        return True

    def _train_one(self) -> bool:
        if not self._has_data:
            return False
        if self._cfg.mode == "lockstep" and self._lockstep is None:
            return False
        t0 = time.perf_counter()
        try:
            self.mapper.train_step()
        except NotReady:
            self._has_data = False
            return False
        except Exception:  # a failing step must not kill the worker; it is logged once per step
            logger.exception("training step failed")
            self._fail_lockstep()
            return False
        now = time.perf_counter()
        self.last_step_s = now - t0
        self.step_times.append(now)
        self.iterations += 1
        self._lockstep_step()
        self._maybe_training_event(now)
        return True

    # ---- execution ------------------------------------------------------------------------

    @staticmethod
    def _start(cmd: Command) -> bool:
        if not cmd.future.set_running_or_notify_cancel():
            return False
        if cmd.expired():
            cmd.future.set_exception(DeadlineExceeded("deadline passed while the request queued"))
            return False
        return True

    def _execute(self, cmd: Command, run: Callable[[Command], Any]) -> None:
        if self._start(cmd):
            self._execute_started(cmd, run)

    def _execute_started(self, cmd: Command, run: Callable[[Command], Any]) -> None:
        try:
            result = run(cmd)
        except Exception as exc:  # the future carries it to the transport
            cmd.future.set_exception(exc)
            return
        self.version = self.mapper.map_version
        if result is not _DEFERRED:
            cmd.future.set_result(result)

    def _run_fast(self, cmd: Command) -> Any:
        if isinstance(cmd, QuerySdf):
            return self.mapper.sdf(cmd.p_W, with_grad=cmd.with_grad, with_color=cmd.with_color)
        return self.engine_status()

    def engine_status(self) -> EngineStatus:
        """Counters of the map and the worker (worker thread, or the query thread under the
        map lock)."""
        now = time.perf_counter()
        recent = [t for t in self.step_times if now - t <= 5.0]
        span = now - recent[0] if len(recent) > 1 else 0.0
        rate = (len(recent) - 1) / span if span > 0 else 0.0
        self.check_memory()
        return EngineStatus(
            warnings=() if self.memory_warning is None else (self.memory_warning,),
            map=self.mapper.status(),
            device=self.device,
            mode=self._cfg.mode,
            queues=self._lanes.depths(),
            iterations_per_s=rate,
            uptime_s=time.monotonic() - self.started_s,
            training=bool(self.step_times) and now - self.step_times[-1] < 1.0,
            warming=self.warming,
        )

    def _run_ingest(self, cmd: Command) -> Any:
        if isinstance(cmd, IngestKeyframe):
            return self._ingest_keyframe(cmd)
        if isinstance(cmd, ApplyGraphUpdate):
            result = self.mapper.apply_graph_update(cmd.update)
            if not result.duplicate:
                self._emit(
                    "graph", fields_moved=tuple(result.fields_moved), graph_seq=cmd.update.seq
                )
            return result
        if isinstance(cmd, SetFramePose):
            self.mapper.set_frame_pose(cmd.T_W_C, cmd.timestamp_s)
            return None
        if isinstance(cmd, SaveMap):
            if self._save is None:
                raise NotReady("the service has no data dir to save to")
            return self._save(self.mapper.state_dict())
        if isinstance(cmd, ResetMap):
            self.mapper.reset()
            self.check_memory()
            self._has_data = False
            self._emit("reset")
            return None
        raise TypeError(f"not an ingest command: {type(cmd).__name__}")

    def check_memory(self) -> None:
        """Refresh ``memory_warning``: set while the device is above its high-water mark."""
        mem = device_memory_mb(self.device)
        if mem is None or mem[1] <= 0 or mem[0] / mem[1] < self._cfg.memory_high_water:
            self.memory_warning = None
            return
        bank = self.mapper.status().field_bank_mb
        self.memory_warning = (
            f"device memory {mem[0]:.0f} of {mem[1]:.0f} MB in use (field bank {bank:.0f} MB, "
            f"high water {self._cfg.memory_high_water:.0%}): new keyframes are refused (BUSY)"
        )

    def _ingest_keyframe(self, cmd: IngestKeyframe) -> Any:
        result = self.mapper.add_keyframe(cmd.keyframe)
        self.check_memory()
        if result.duplicate:
            return result
        self._has_data = True
        self._emit(
            "keyframe",
            fields_added=tuple(result.fields_added),
            keyframe_id=cmd.keyframe.keyframe_id,
        )
        if self._cfg.mode == "lockstep" and self._iterations_per_frame > 0:
            self._lockstep = _Lockstep(cmd, result, self._iterations_per_frame)
            return _DEFERRED
        return result

    # ---- lockstep -------------------------------------------------------------------------

    def _lockstep_step(self) -> None:
        if self._lockstep is None:
            return
        self._lockstep.steps_left -= 1
        if self._lockstep.steps_left <= 0:
            self._finish_lockstep()

    def _finish_lockstep(self) -> None:
        pending, self._lockstep = self._lockstep, None
        self.version = self.mapper.map_version
        if pending is not None:
            pending.command.future.set_result(pending.result)

    def _fail_lockstep(self) -> None:
        # The keyframe is stored; only its training failed. Ack it so the client moves on.
        self._finish_lockstep()

    # ---- events ---------------------------------------------------------------------------

    def _emit(self, kind: str, **kw: Any) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(EngineEvent(kind=kind, map_version=self.mapper.map_version, **kw))
        except Exception:  # an observer must never break the worker
            logger.exception("map event callback failed")

    def _maybe_training_event(self, now: float) -> None:
        if now - self._last_event_s >= self._cfg.event_interval_s:
            self._last_event_s = now
            self._emit("training")


_DEFERRED = object()
"""Marker: the command's future is resolved later (a lockstep keyframe)."""
