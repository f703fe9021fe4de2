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
        if self._cfg.slow_share >= 1 or self._slow_debt_s <= 0:
            return True
        return not self._training_wanted(train)

    def _training_wanted(self, train: bool) -> bool:
        if not train or not self._has_data:
            return False
        return self._cfg.mode == "continuous" or self._lockstep is not None

    def _note_train_time(self, step_s: float) -> None:
        share = self._cfg.slow_share
        if self._slow is None or share >= 1:
            return
        credit = step_s * share / (1.0 - share)
        self._slow_debt_s = max(-self._cfg.slow_unit_s, self._slow_debt_s - credit)

    def _slow_unit(self) -> bool:
        if self._slow is None:
            self._slow_debt_s = 0.0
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
        cmd, job = self._slow
        if cmd.given_up():  # its deadline passed, or its caller stopped waiting: drop it
            self._abort_slow(
                DeadlineExceeded(
                    f"deadline passed after {self._slow_units} units of work "
                    f"({self._slow_work_s:.1f} s): the query was cancelled"
                )
            )
            return True
        try:
            with self.map_lock.write():
                t0 = time.perf_counter()
                try:
                    next(job)
                finally:
                    spent = time.perf_counter() - t0
                    self._slow_debt_s += spent
                    self._slow_work_s += spent
                    self._slow_units += 1
        except StopIteration as done:
            self._slow = None
            self.version = self.mapper.map_version
            cmd.future.set_result(done.value)
        except Exception as exc:
            self._slow = None
            self._fail(cmd, exc)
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
