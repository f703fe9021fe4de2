"""How the worker runs one command: start it, dispatch it by type, resolve its future.

Also what follows from a command: a lockstep keyframe's ack, deferred until the training steps
it is owed have run, and the map events (keyframe, graph, reset, training) sent to the
engine's observer.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ngm_service.core.errors import DeadlineExceeded, NotReady
from ngm_service.engine.commands import (
    ApplyGraphUpdate,
    Command,
    EngineEvent,
    EngineStatus,
    IngestKeyframe,
    QuerySdf,
    ResetMap,
    SaveMap,
    SetFramePose,
)
from ngm_service.engine.device_memory import device_memory_mb

# the worker's messages keep one logger name, whichever of its modules writes them
logger = logging.getLogger("ngm_service.engine.worker")

EventCallback = Callable[[EngineEvent], None]


@dataclass
class Lockstep:
    """A keyframe whose ack waits for the training steps it is owed."""

    command: Command
    result: Any
    steps_left: int


class CommandExecution:
    """Running commands; mixed into ``engine.worker.Worker``, whose ``__init__`` sets the state
    these methods use."""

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
        except Exception as exc:
            self._fail(cmd, exc)
            return
        self.version = self.mapper.map_version
        if result is not _DEFERRED:
            cmd.future.set_result(result)

    def _fail(self, cmd: Command, exc: Exception) -> None:
        """Fail ``cmd`` with ``exc`` (its future carries it to the transport); a device fault
        also trips the latch that stops the service (``engine.device_fault``)."""
        cmd.future.set_exception(exc)
        self.faults.check(exc)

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
            warm_up=self.warm_up.state(),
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

    def check_memory_if_older(self, max_age_s: float) -> None:
        """``check_memory`` unless it ran within ``max_age_s`` (any thread: before an ingest
        is admitted, so that the guard sees memory others took since the last keyframe)."""
        if time.monotonic() - getattr(self, "_memory_checked_s", float("-inf")) >= max_age_s:
            self.check_memory()

    def check_memory(self) -> None:
        """Refresh ``memory_warning``: set while the device (on CPU: the container's cgroup
        limit when tighter than the host's RAM) is above its high-water mark."""
        self._memory_checked_s = time.monotonic()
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
            self._lockstep = Lockstep(cmd, result, self._iterations_per_frame)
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
