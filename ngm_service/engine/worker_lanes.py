"""The worker's lanes: how one turn takes its unit of work from each (see ``engine.worker``).

The fast lane's queued queries, one unit of the current slow query (a tile of a rendered view,
a mesh batch; within the time share ``engine.slow_share``, dropped once its deadline passed),
one ingest command (and the newest frame pose), or one training step.
"""

from __future__ import annotations

import logging
import queue
import time
from contextlib import nullcontext
from typing import Any

from ngm_service.core.errors import DeadlineExceeded, NotReady
from ngm_service.engine.commands import IngestKeyframe, SaveMap
from ngm_service.engine.slow_jobs import check_cost, slow_job

# the worker's messages keep one logger name, whichever of its modules writes them
logger = logging.getLogger("ngm_service.engine.worker")


class LaneService:
    """Serving the lanes; mixed into ``engine.worker.Worker``, whose ``__init__`` sets the state
    these methods use (they run its commands through ``worker_execution.CommandExecution``)."""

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

    def refresh_spheres(self) -> None:
        """Publish the map's field spheres (read by ``MappingEngine.submit`` for the mesh cost
        bound; the worker calls this after every ingest command)."""
        spheres = getattr(self.mapper, "field_spheres_W", None)
        self.spheres = spheres() if callable(spheres) else None

    def _slow_due(self, train: bool) -> bool:
        """The time share (``engine.slow_share``): the next mesh or render unit runs once
        training has had its share since the last one, or at once when there is no training
        to share the worker with (no data, lockstep without steps owed, draining). Training
        held back for a moment after a query (``query_grace_s``) still counts as training: the
        grace is not a gap for slow units to fill."""
        if self._cfg.slow_share >= 1 or self._slow_debt_s <= 0 or self._in_burst():
            return True
        return not self._training_wanted(train)

    def _in_burst(self) -> bool:
        """The current slow query is within its first ``slow_burst_s`` of work."""
        return self._slow is not None and self._slow_work_s < self._cfg.slow_burst_s

    def _train_due(self) -> bool:
        """During a mesh or render: a training step runs once training has waited
        ``max_train_gap_s``, and after the query's first ``slow_burst_s`` of work also once
        the slow units have had their share (``engine.slow_share``; 1: one unit and one step
        per turn)."""
        if self._training_overdue(True):
            return True
        if self._in_burst():
            return False
        return self._cfg.slow_share >= 1 or self._slow_debt_s > 0

    def _training_wanted(self, train: bool) -> bool:
        if not train or not self._has_data:
            return False
        return self._cfg.mode == "continuous" or self._lockstep is not None

    def _note_train_time(self, step_s: float) -> None:
        share = self._cfg.slow_share
        if self._slow is None or share >= 1:
            return
        credit = step_s * share / (1.0 - share)
        # bank at most one step's credit (or one unit): slow units catch up on the last step
        # only, not on a stretch of training before the request came
        bound = max(credit, self._cfg.slow_unit_s)
        self._slow_debt_s = max(-bound, self._slow_debt_s - credit)

    def _slow_unit(self) -> bool:
        if self._slow is None:
            self._slow_debt_s = 0.0
            repairing = self._cfg.slow_waits_for_repair and getattr(self.mapper, "prior_stale", 0)
            if self._lanes.ingest.qsize() or repairing:
                # read your writes: a mesh or render starts once the keyframes and graph
                # updates acknowledged before it are in the map (ingest drains in ~0.1 s
                # each); the priors a graph update left stale are fused again meanwhile
                if self._slow_blocked_s is None and self._lanes.slow.qsize():
                    self._slow_blocked_s = time.perf_counter()
                return False
            try:
                cmd = self._lanes.slow.get_nowait()
            except queue.Empty:
                return False
            if not self._start(cmd):
                self._slow_blocked_s = None
                return True
            try:  # checked at submit already; the map may have grown since
                self.refresh_spheres()
                check_cost(self.mapper, cmd, self._cfg, self.spheres)
            except Exception as exc:  # InvalidInput: beyond the cost bound
                cmd.future.set_exception(exc)
                return True
            job = slow_job(
                self.mapper, cmd, self._cfg.render_chunk_pixels, unit_s=self._cfg.slow_unit_s
            )
            self._slow = (cmd, job)
            self._slow_work_s, self._slow_units = 0.0, 0
            self._slow_started = _started(cmd, self._slow_blocked_s)
            self._slow_blocked_s = None
        cmd, job = self._slow
        if self._drop_if_given_up():  # its deadline passed, or its caller stopped waiting
            return True
        try:
            with self.map_lock.write():
                t0 = time.perf_counter()
                try:
                    next(job)
                finally:
                    spent = time.perf_counter() - t0
                    if not self._in_burst():  # the burst's work is not paid back by training
                        self._slow_debt_s += spent
                    self._slow_work_s += spent
                    self._slow_units += 1
        except StopIteration as done:
            self._slow = None
            self.version = self.mapper.map_version
            _add_timings(done.value, self._slow_started, self._slow_work_s)
            cmd.future.set_result(done.value)
        except Exception as exc:
            self._slow = None
            self._fail(cmd, exc)
        return True

    def _drop_if_given_up(self) -> bool:
        """Drop the slow query in progress now if nobody waits for it any more (checked every
        turn, also while it waits for its share)."""
        if self._slow is None or not self._slow[0].given_up():
            return False
        self._abort_slow(
            DeadlineExceeded(
                f"deadline passed after {self._slow_units} units of work "
                f"({self._slow_work_s:.1f} s): the query was cancelled"
            )
        )
        return True

    def _abort_slow(self, exc: Exception) -> None:
        """Drop the mesh or render in progress; its future fails with ``exc``."""
        if self._slow is None:
            return
        (cmd, job), self._slow = self._slow, None
        job.close()
        if not cmd.future.done():
            cmd.future.set_exception(exc)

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
        # a keyframe's ingest (its back-projection and field planning take longer). A save
        # changes nothing: this thread is the map's only writer, so queries go on while it
        # writes (the soak's 1.8 GB checkpoints held them for 5 s under the write lock).
        own_guard = isinstance(cmd, IngestKeyframe) and getattr(self.mapper, "write_guard", None)
        with nullcontext() if own_guard or isinstance(cmd, SaveMap) else self.map_lock.write():
            self._execute(cmd, self._run_ingest)
        self.refresh_spheres()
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
        except Exception as exc:  # a failing step must not kill the worker...
            if not self.faults.check(exc):  # ...unless the device failed (the latch stops it)
                logger.exception("training step failed")
            self._fail_lockstep()
            return False
        now = time.perf_counter()
        self.last_step_s = now - t0
        self._note_train_time(self.last_step_s)
        self.step_times.append(now)
        self.iterations += 1
        self._lockstep_step()
        self._maybe_training_event(now)
        return True


def _started(cmd: Any, blocked_s: float | None) -> tuple[float, float, float]:
    """``(queue_s, refusion_s, start time)`` of a slow command starting now: its time in the
    lane, split at the moment it first waited for ingest or prior re-fusion to finish."""
    now = time.perf_counter()
    waited = 0.0 if blocked_s is None else max(0.0, now - max(blocked_s, cmd.created_s))
    return max(0.0, now - cmd.created_s - waited), waited, now


def _add_timings(result: Any, started: tuple[float, float, float], work_s: float) -> None:
    """The engine's part of a mesh's ``timings``: queue, re-fusion and the other work that
    ran between its units."""
    timings = getattr(result, "timings", None)
    if timings is None:
        return
    queue_s, refusion_s, t0 = started
    timings["queue_s"] = queue_s
    timings["refusion_s"] = refusion_s
    timings["other_work_s"] = max(0.0, time.perf_counter() - t0 - work_s)
