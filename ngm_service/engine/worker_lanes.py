"""The worker's lanes: how one turn takes its unit of work from each (see ``engine.worker``).

The fast lane's queued queries, one unit of the current slow query (a band of a rendered view,
a mesh batch), one ingest command (and the newest frame pose), or one training step.
"""

from __future__ import annotations

import logging
import queue
import time
from contextlib import nullcontext

from ngm_service.core.errors import NotReady
from ngm_service.engine.commands import IngestKeyframe
from ngm_service.engine.slow_jobs import slow_job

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
