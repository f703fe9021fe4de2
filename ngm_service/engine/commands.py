"""The engine's seam: commands, their lanes and queues, results, events, the mapper protocol.

Every command carries a ``concurrent.futures.Future`` that the worker resolves with the command's
result or a domain exception (``core.errors``). Queries carry a deadline (monotonic seconds):
one that is still queued when its deadline passes fails with ``DeadlineExceeded``, and so does
one cut into units (mesh, render, a big SDF query) whose deadline passes between two units.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np

from ngm_service.core.types import (
    GraphUpdate,
    Intrinsics,
    Keyframe,
    MapStatus,
    MeshResult,
    RenderResult,
    SdfResult,
    StepReport,
)
from ngm_service.engine.warm_up import WarmUpState


class Lane(Enum):
    """Which queue a command waits in; the worker serves them in this order."""

    FAST = "fast"
    """SDF and status queries: served before anything else."""
    SLOW = "slow"
    """Mesh and render queries: run in chunks between fast queries."""
    INGEST = "ingest"
    """Keyframes, graph updates, frame poses, save and reset: in arrival order."""


@dataclass
class Command:
    """Base of every command: a future and an optional deadline."""

    deadline_s: float | None = field(default=None, kw_only=True)
    """``time.monotonic()`` after which the command is not started any more."""
    future: Future[Any] = field(default_factory=Future, init=False, repr=False, kw_only=True)
    """Resolved by the worker with the result or a domain exception."""
    abandoned: bool = field(default=False, init=False, repr=False, kw_only=True)
    """The caller stopped waiting (``MappingEngine.call`` timed out): a command cut into
    units (mesh, render, a big SDF query) is dropped before its next unit."""
    created_s: float = field(default_factory=time.perf_counter, init=False, repr=False)
    """``time.perf_counter()`` when it was made (a mesh reports its time in the queue)."""
    lane = Lane.INGEST

    def expired(self, now_s: float | None = None) -> bool:
        """True when the deadline has passed.

        Args:
            now_s: ``time.monotonic()`` value to compare with (now when None).

        Returns:
            Whether the command may no longer start.
        """
        if self.deadline_s is None:
            return False
        return (time.monotonic() if now_s is None else now_s) > self.deadline_s

    def given_up(self) -> bool:
        """True when nobody waits for the result any more (deadline passed or abandoned)."""
        return self.abandoned or self.future.cancelled() or self.expired()


@dataclass
class IngestKeyframe(Command):
    """Store a keyframe and instantiate its fields; resolves to the mapper's ingest result."""

    keyframe: Keyframe
    writer: str | None = field(default=None, kw_only=True)
    """The sending front-end's writer id (``engine.writer_lease``); None: anonymous."""


@dataclass
class ApplyGraphUpdate(Command):
    """Move keyframes (and their fields); resolves to the mapper's graph result."""

    update: GraphUpdate
    writer: str | None = field(default=None, kw_only=True)
    """The sending front-end's writer id (``engine.writer_lease``); None: anonymous."""


@dataclass
class SetFramePose(Command):
    """The tracking pose of the current frame (best effort); resolves to None."""

    T_W_C: np.ndarray
    timestamp_s: float


@dataclass
class SaveMap(Command):
    """Write a checkpoint to the data dir; resolves to its path."""


@dataclass
class ResetMap(Command):
    """Forget every keyframe and field; resolves to None."""


@dataclass
class QuerySdf(Command):
    """SDF (and optionally gradient and colour) at world points; resolves to ``SdfResult``."""

    p_W: np.ndarray
    with_grad: bool = False
    with_color: bool = False
    lane = Lane.FAST


@dataclass
class GetStatus(Command):
    """Counters of the engine and the map; resolves to ``EngineStatus``."""

    lane = Lane.FAST


@dataclass
class ExtractMesh(Command):
    """Marching cubes over the map; resolves to ``MeshResult``."""

    voxel_size_m: float
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    since_version: int | None = None
    """Only the blocks that changed after this map version (a changed-region mesh)."""
    lane = Lane.SLOW


@dataclass
class RenderView(Command):
    """Render RGB and depth from a camera; resolves to ``RenderResult``."""

    T_W_C: np.ndarray
    intrinsics: Intrinsics
    lane = Lane.SLOW


@dataclass(frozen=True)
class QueueDepths:
    """Commands waiting per lane."""

    fast: int
    slow: int
    ingest: int

    @property
    def total(self) -> int:
        """All waiting commands."""
        return self.fast + self.slow + self.ingest


@dataclass(frozen=True)
class EngineStatus:
    """What a status query returns.

    Attributes:
        map: Counters of the map.
        device: Device the map lives on (``cpu``, ``cuda``, ``cuda:0``).
        mode: ``continuous`` or ``lockstep``.
        queues: Commands waiting per lane.
        iterations_per_s: Training steps per second over the last few seconds.
        uptime_s: Seconds since the engine started.
        training: Whether the worker trained within the last second.
        warnings: Operator warnings (e.g. device memory nearly full: keyframes refused).
        warm_up: Kernels still compiling in the background (the service works meanwhile,
            slower: ``engine.warm_up``).
    """

    map: MapStatus
    device: str
    mode: str
    queues: QueueDepths
    iterations_per_s: float
    uptime_s: float
    training: bool
    warnings: tuple[str, ...] = ()
    warm_up: WarmUpState = field(default_factory=lambda: WarmUpState(False))


@dataclass(frozen=True)
class EngineEvent:
    """A change of the map, reported to the ``on_event`` callback (from the worker thread).

    Attributes:
        kind: ``keyframe``, ``graph``, ``reset`` or ``training``.
        map_version: The map version after the change.
        fields_added: Ids of new fields.
        fields_moved: Ids of fields whose pose changed.
        keyframe_id: The keyframe that caused it, when one did.
        graph_seq: The graph update that caused it, when one did.
    """

    kind: str
    map_version: int
    fields_added: tuple[int, ...] = ()
    fields_moved: tuple[int, ...] = ()
    keyframe_id: int | None = None
    graph_seq: int | None = None


class MapperLike(Protocol):
    """What the engine needs from the map composition (``engine.mapper.Mapper``)."""

    @property
    def map_version(self) -> int: ...

    def add_keyframe(self, kf: Keyframe) -> Any: ...

    def apply_graph_update(self, upd: GraphUpdate) -> Any: ...

    def set_frame_pose(self, T_W_C: np.ndarray, timestamp_s: float) -> None: ...

    def train_step(self) -> StepReport: ...

    def sdf(
        self, p_W: np.ndarray, *, with_grad: bool = False, with_color: bool = False
    ) -> SdfResult: ...

    def mesh(self, voxel_size_m: float, bounds: Any = None) -> MeshResult: ...

    def render(self, T_W_C: np.ndarray, intrinsics: Intrinsics) -> RenderResult: ...

    def status(self) -> MapStatus: ...

    def keyframe_ids(self) -> list[int]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def reset(self) -> None: ...


@dataclass
class Lanes:
    """The three bounded queues, shared by the engine facade and the worker."""

    fast: queue.Queue[Command]
    slow: queue.Queue[Command]
    ingest: queue.Queue[Command]
    wake: threading.Event
    latest_frame: Command | None = None
    """The newest tracking pose; best effort, so a newer one replaces it (never queues up)."""
    _frame_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def put_frame(self, cmd: Command) -> None:
        """Replace the pending tracking pose (the replaced one resolves to None)."""
        with self._frame_lock:
            old, self.latest_frame = self.latest_frame, cmd
        if old is not None and old.future.set_running_or_notify_cancel():
            old.future.set_result(None)
        self.wake.set()

    def take_frame(self) -> Command | None:
        """Remove and return the pending tracking pose."""
        with self._frame_lock:
            cmd, self.latest_frame = self.latest_frame, None
        return cmd

    def of(self, lane: Lane) -> queue.Queue[Command]:
        """The queue of a lane."""
        return {Lane.FAST: self.fast, Lane.SLOW: self.slow, Lane.INGEST: self.ingest}[lane]

    def depths(self) -> QueueDepths:
        """Commands waiting per lane."""
        return QueueDepths(self.fast.qsize(), self.slow.qsize(), self.ingest.qsize())


def fail_pending(lanes: Lanes, exc: Exception) -> int:
    """Fail every command still queued (after the worker stopped).

    Args:
        lanes: The queues.
        exc: Exception set on each future.

    Returns:
        How many commands were failed.
    """
    n = 0
    frame = lanes.take_frame()
    if frame is not None and frame.future.set_running_or_notify_cancel():
        frame.future.set_result(None)
    for q in (lanes.fast, lanes.slow, lanes.ingest):
        while True:
            try:
                cmd = q.get_nowait()
            except queue.Empty:
                break
            fut: Future[Any] = cmd.future
            if fut.set_running_or_notify_cancel():
                fut.set_exception(exc)
            n += 1
    return n


@dataclass(frozen=True)
class Accepted:
    """Result of an ingest acknowledged on acceptance (``EngineConfig.ack == "accepted"``).

    Attributes:
        id: Keyframe id or graph ``seq``.
        duplicate: The same id was accepted before (nothing was queued).
    """

    id: int
    duplicate: bool


def log_failed_ingest(fut: Future[Any]) -> None:
    """Done-callback of an ingest acknowledged on acceptance: log a later failure."""
    if not fut.cancelled() and fut.exception() is not None:
        logging.getLogger(__name__).error(
            "accepted ingest failed in the mapper: %s", fut.exception()
        )


def ingest_key(cmd: Command) -> tuple[str, int] | None:
    """Dedupe key of an ingest command (``("keyframe", id)`` / ``("graph", seq)``), else None."""
    if isinstance(cmd, IngestKeyframe):
        return ("keyframe", cmd.keyframe.keyframe_id)
    if isinstance(cmd, ApplyGraphUpdate):
        return ("graph", cmd.update.seq)
    return None
