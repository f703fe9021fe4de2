"""``MappingEngine``: submit commands from any thread, get futures; one worker owns the map.

Example:
    >>> engine = MappingEngine(mapper, EngineConfig(), iterations_per_frame=5)  # doctest: +SKIP
    >>> engine.start()                                                         # doctest: +SKIP
    >>> sdf = engine.call(QuerySdf(p_W, deadline_s=time.monotonic() + 1), timeout_s=1)  # +SKIP
    >>> engine.stop()                                                          # doctest: +SKIP
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Any

from ngm_service.core.errors import (
    DeadlineExceeded,
    InvalidInput,
    NotReady,
    Overloaded,
    UnknownKeyframe,
)
from ngm_service.core.types import GraphUpdate, MeshResult
from ngm_service.engine.commands import (
    Accepted,
    ApplyGraphUpdate,
    Command,
    IngestKeyframe,
    Lane,
    Lanes,
    MapperLike,
    QueueDepths,
    ResetMap,
    SetFramePose,
    fail_pending,
    ingest_key,
    log_failed_ingest,
)
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.image_size import ImageSizeRule
from ngm_service.engine.map_lock import MapLock
from ngm_service.engine.query_thread import QueryThread
from ngm_service.engine.worker import EventCallback, Worker

logger = logging.getLogger(__name__)

_EMPTY_PLY = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
    b"property float y\nproperty float z\nelement face 0\n"
    b"property list uchar int vertex_indices\nend_header\n"
)
CHECKPOINT_SCHEMA = 1
"""Layout version of the mapper state written into checkpoints."""


class MappingEngine:
    """Bounded queues in front of the one worker thread that owns the device and the map.

    Ingest is idempotent while in flight: a keyframe id (or graph ``seq``) that is already
    queued returns the future of the queued command instead of queueing a second copy; once
    applied, the mapper itself reports duplicates.

    Args:
        mapper: The map composition (``engine.mapper.Mapper``).
        cfg: Queue bounds and the training schedule.
        iterations_per_frame: Training steps per keyframe in lockstep mode.
        device: Name of the device, for status.
        data_dir: Where the write-ahead log and checkpoints go (None: everything stays in
            memory and save is refused).
        on_event: Called on the worker thread after every change of the map; must not block.
        mesh_encoder: ``(MeshResult, "ply" | "glb") -> bytes`` (``queries.mesh.mesh_to_bytes``,
            injected by the composition root so that the transport never imports queries).
        config_hash: Hash of the settings, stored with checkpoints (``storage.checkpoint``).
    """

    def __init__(
        self,
        mapper: MapperLike,
        cfg: EngineConfig,
        *,
        iterations_per_frame: int = 5,
        device: str = "cpu",
        data_dir: Path | None = None,
        on_event: EventCallback | None = None,
        mesh_encoder: Callable[[MeshResult, str], bytes] | None = None,
        config_hash: str = "",
    ) -> None:
        self.cfg = cfg
        self._mesh_encoder = mesh_encoder
        self._config_hash = config_hash
        self.device = device
        self.data_dir = data_dir
        self._lanes = Lanes(
            fast=queue.Queue(cfg.query_queue_size),
            slow=queue.Queue(cfg.slow_queue_size),
            ingest=queue.Queue(cfg.ingest_queue_size),
            wake=threading.Event(),
        )
        save = self._write_checkpoint if data_dir is not None else None
        lock = MapLock()
        self._worker = Worker(
            mapper,
            self._lanes,
            cfg,
            iterations_per_frame=iterations_per_frame,
            device=device,
            save=save,
            on_event=on_event,
            map_lock=lock,
            concurrent_queries=cfg.query_thread,
        )
        self._queries = (
            QueryThread(self._worker, self._lanes, lock, cfg.query_batch_points)
            if cfg.query_thread
            else None
        )
        if cfg.query_thread:
            mapper.write_guard = lock.write  # the optimizer's write-back of each step
        self._stop = threading.Event()
        self._drain = threading.Event()
        self._thread: threading.Thread | None = None
        self._accepting = False
        self._lock = threading.Lock()
        self._in_flight: dict[tuple[str, int], Future[Any]] = {}
        self._accepted: set[tuple[str, int]] = set()
        self._graph_seq: int | None = None  # newest graph seq accepted or applied
        self._image_size = ImageSizeRule()
        self._journal = _Journal.open(data_dir) if data_dir is not None and cfg.journal else None

    @property
    def mapper(self) -> MapperLike:
        """The map this engine serves (for in-process tools and tests: hold
        ``map_lock.query()`` while it trains, or read it once it is idle, as after a lockstep
        run)."""
        return self._worker.mapper

    @property
    def map_lock(self) -> MapLock:
        """The lock around every change of the map and every query."""
        return self._worker.map_lock

    # ---- lifecycle ------------------------------------------------------------------------

    def start(self) -> None:
        """Start the worker thread and accept commands."""
        if self._thread is not None:
            raise RuntimeError("engine already started")
        self._thread = threading.Thread(target=self._run, name="ngm-engine", daemon=True)
        self._accepting = True
        self._thread.start()
        if self._queries is not None:
            self._queries.start(self._stop, self._drain)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop accepting, finish queued work, write a checkpoint (if configured), stop.

        Args:
            timeout_s: Longest wait for the queued work; what is left fails with NotReady.
        """
        self._accepting = False
        if self._thread is None:
            return
        self._drain.set()
        self._lanes.wake.set()
        self._thread.join(timeout_s)
        if self._queries is not None:
            self._queries.join(5.0)
        self._stop.set()
        self._lanes.wake.set()
        self._thread.join(5.0)
        failed = fail_pending(self._lanes, NotReady("the service is shutting down"))
        if failed:
            logger.warning("shutdown: %d queued commands were not run", failed)
        self._thread = None
        if self._journal is not None:
            self._journal.wal.close()

    @property
    def running(self) -> bool:
        """True while the worker accepts commands."""
        return self._accepting and self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        try:
            self._worker.run(self._stop, self._drain)
        except Exception:  # the worker catches per command; this is a bug, log it loudly
            logger.exception("engine worker died")
            self._accepting = False
            return
        if self._drain.is_set() and self.data_dir is not None and self.cfg.checkpoint_on_shutdown:
            try:
                path = self._write_checkpoint(self._worker.mapper.state_dict())
                logger.info("checkpoint written to %s", path)
            except Exception:  # shutdown goes on; the log says why
                logger.exception("final checkpoint failed")

    # ---- commands -------------------------------------------------------------------------

    def submit(self, cmd: Command) -> Future[Any]:
        """Queue a command.

        Args:
            cmd: Any command of ``engine.commands``.

        Returns:
            The command's future, or the future of an identical ingest already in flight.

        Raises:
            Overloaded: The command's queue is full, or (keyframes) device memory is above
                ``memory_high_water``.
            NotReady: The engine is not running (not started, or shutting down).
            UnknownKeyframe: A new graph update names keyframe ids never received (neither
                stored nor queued); nothing is logged or applied and its seq stays free.
        """
        if not self.running:
            raise NotReady("the engine is not running")
        if isinstance(cmd, SetFramePose):
            self._lanes.put_frame(cmd)
            return cmd.future
        warning = self._worker.memory_warning
        if warning is not None and isinstance(cmd, IngestKeyframe):
            raise Overloaded(warning)  # BUSY now rather than out of memory later
        key = ingest_key(cmd)
        if cmd.lane is not Lane.INGEST:
            self._enqueue(cmd)
            return cmd.future
        with self._lock:
            if key is not None and self._is_stale(key):
                return _resolved(Accepted(key[1], True))  # neither logged nor queued again
            if isinstance(cmd, ApplyGraphUpdate):
                self._check_known(cmd.update)  # before the log: a refused seq stays free
            if isinstance(cmd, IngestKeyframe) and (key is None or key not in self._in_flight):
                self._image_size.check(cmd.keyframe.depth_m)  # before the log and the ack
            if key is not None and self._acks_on_accept():
                return self._accept(cmd, key)
            if key is not None and key in self._in_flight:
                return self._in_flight[key]
            self._log(cmd)
            self._enqueue(cmd)
            if isinstance(cmd, ResetMap):
                self._accepted.clear()
                self._graph_seq = None
                self._image_size.reset()
            if key is not None:
                self._in_flight[key] = cmd.future
                cmd.future.add_done_callback(lambda f, k=key: self._settle(k, f))
        return cmd.future

    def _is_stale(self, key: tuple[str, int]) -> bool:
        """An id already stored, or a graph seq not newer than one accepted (caller locks)."""
        if key[0] == "graph" and self._graph_seq is not None and key[1] <= self._graph_seq:
            return True
        return key in self._accepted and not self._acks_on_accept()

    def _check_known(self, upd: GraphUpdate) -> None:
        """Refuse an update naming keyframes neither stored nor queued (caller locks); ingest
        is FIFO, so a queued keyframe is stored before the update is applied."""
        for name, ids in (("poses", upd.poses_W_C), ("removed", upd.removed)):
            unknown = sorted(
                k
                for k in {int(k) for k in ids}
                if ("keyframe", k) not in self._accepted and ("keyframe", k) not in self._in_flight
            )
            if unknown:
                shown = ", ".join(map(str, unknown[:5]))
                more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
                raise UnknownKeyframe(
                    f"{name}: keyframes {shown}{more} were never received by this map; graph "
                    f"update seq {upd.seq} is refused (nothing applied; send the keyframes first)"
                )

    def _mark(self, key: tuple[str, int]) -> None:
        self._accepted.add(key)
        if key[0] == "graph":
            self._graph_seq = max(key[1], -1 if self._graph_seq is None else self._graph_seq)

    def _enqueue(self, cmd: Command) -> None:
        try:
            self._lanes.of(cmd.lane).put_nowait(cmd)
        except queue.Full:
            raise Overloaded(f"the {cmd.lane.value} queue is full") from None
        self._lanes.wake.set()

    def _log(self, cmd: Command) -> None:
        """Make an ingest command durable before it is queued (caller holds the lock)."""
        if self._journal is None or ingest_key(cmd) is None:
            return
        if self._lanes.ingest.full():
            raise Overloaded("the ingest queue is full")
        self._journal.append(cmd)

    def _acks_on_accept(self) -> bool:
        return self.cfg.ack == "accepted" and self.cfg.mode == "continuous"

    def _accept(self, cmd: Command, key: tuple[str, int]) -> Future[Any]:
        """Queue an ingest command and resolve at once (``ack="accepted"``); caller holds lock."""
        duplicate = key in self._accepted
        if not duplicate:
            self._log(cmd)
            self._enqueue(cmd)
            self._mark(key)
            cmd.future.add_done_callback(log_failed_ingest)
        done: Future[Any] = Future()
        done.set_result(Accepted(key[1], duplicate))
        return done

    def call(self, cmd: Command, timeout_s: float) -> Any:
        """Submit and wait for the result.

        Args:
            cmd: The command.
            timeout_s: Longest wait.

        Returns:
            The command's result.

        Raises:
            DeadlineExceeded: No result within ``timeout_s`` (the command is cancelled if queued).
            Exception: Whatever the command raised (domain errors of ``core.errors``).
        """
        fut = self.submit(cmd)
        try:
            return fut.result(timeout_s)
        except FutureTimeout:
            fut.cancel()
            raise DeadlineExceeded(f"no result within {timeout_s:.3g} s") from None

    def encode_mesh(self, mesh: MeshResult, fmt: str) -> bytes:
        """Encode a mesh as a PLY or GLB file, on the caller's thread (not the worker's).

        Raises:
            NotReady: No mesh encoder was configured.
        """
        if self._mesh_encoder is None:
            raise NotReady("this engine has no mesh encoder")
        if len(mesh.vertices_W) == 0 and fmt == "ply":
            return _EMPTY_PLY  # an empty map (trimesh cannot export zero vertices with colours)
        return self._mesh_encoder(mesh, fmt)

    def depths(self) -> QueueDepths:
        """Commands waiting per lane (any thread)."""
        return self._lanes.depths()

    @property
    def map_version(self) -> int:
        """Map version after the last command or step the worker ran (any thread)."""
        return self._worker.version

    def set_event_callback(self, on_event: EventCallback | None) -> None:
        """Set the callback the worker calls after every change of the map (must not block)."""
        self._worker.on_event = on_event

    @property
    def iterations(self) -> int:
        """Training steps run so far (any thread; read without a lock)."""
        return self._worker.iterations

    def _settle(self, key: tuple[str, int], fut: Future[Any]) -> None:
        with self._lock:
            self._in_flight.pop(key, None)
            if not fut.cancelled() and fut.exception() is None:
                self._mark(key)  # stored: a resend is a duplicate, never logged twice

    # ---- checkpoints ----------------------------------------------------------------------

    def checkpoint_dir(self) -> Path | None:
        """Where checkpoints live (``<data_dir>/checkpoints``; None without a data dir)."""
        from ngm_service.storage.recovery import checkpoint_dir

        return None if self.data_dir is None else checkpoint_dir(self.data_dir)

    def recover(self) -> int:
        """Rebuild the map from the data dir before ``start``: newest checkpoint + log tail.

        Returns:
            How many logged keyframes and graph updates were replayed after the checkpoint.
        """
        if self._thread is not None:
            raise RuntimeError("recover before starting the engine")
        if self.data_dir is None:
            return 0
        from ngm_service.storage.recovery import recover

        wal = None if self._journal is None else self._journal.wal
        state = recover(self.data_dir, wal=wal)
        for warning in state.warnings:
            logger.warning("recovery: %s", warning)
        mapper = self._worker.mapper
        try:
            return self._replay(mapper, state)
        finally:
            self._image_size.seed(mapper)

    def _replay(self, mapper: Any, state: Any) -> int:
        """Load the checkpoint and apply the log tail (``recover``)."""
        if state.checkpoint_state is not None and state.meta is not None:
            if state.meta.config_hash != self._config_hash:
                logger.warning("checkpoint %s was written with other settings", state.meta.sequence)
            mapper.load_state_dict(state.checkpoint_state)
            for kid in mapper.keyframe_ids():  # known to graph updates, resends are duplicates
                self._mark(("keyframe", kid))
            self._worker.mark_has_data()
        for record in state.tail_records:
            if record.kind == "keyframe":
                mapper.add_keyframe(record.value)
                self._mark(("keyframe", record.value.keyframe_id))
            else:
                mapper.apply_graph_update(record.value)
                self._mark(("graph", record.value.seq))
            self._worker.mark_has_data()
        self._worker.version = mapper.map_version
        seq = mapper.status().last_graph_seq
        if seq is not None:
            self._mark(("graph", int(seq)))
        logger.info(
            "recovered %s + %d logged records from %s",
            "a checkpoint" if state.checkpoint_state is not None else "no checkpoint",
            len(state.tail_records),
            self.data_dir,
        )
        return len(state.tail_records)

    def _write_checkpoint(self, state: dict[str, Any]) -> str:
        from ngm_service.storage.checkpoint import save_checkpoint

        folder = self.checkpoint_dir()
        assert folder is not None
        with self._lock:  # no append between reading the log position and saving
            position = None if self._journal is None else self._journal.covered()
        path = save_checkpoint(
            folder,
            state,
            wal_position=position,
            config_hash=self._config_hash,
            schema_version=CHECKPOINT_SCHEMA,
        )
        return str(path)


def _resolved(result: Any) -> Future[Any]:
    fut: Future[Any] = Future()
    fut.set_result(result)
    return fut


class _Journal:
    """The write-ahead log of the data dir, and the records not yet applied to the map."""

    def __init__(self, wal: Any) -> None:
        self.wal = wal
        self._unapplied: deque[Any] = deque()
        self._lock = threading.Lock()

    @classmethod
    def open(cls, data_dir: Path) -> _Journal:
        from ngm_service.storage.recovery import wal_dir
        from ngm_service.storage.wal import WriteAheadLog

        return cls(WriteAheadLog(wal_dir(data_dir)))

    def append(self, cmd: Command) -> None:
        """Append (written and fsynced) a keyframe or graph update before it is queued."""
        try:
            if isinstance(cmd, IngestKeyframe):
                position = self.wal.append_keyframe(cmd.keyframe)
            else:
                assert isinstance(cmd, ApplyGraphUpdate)
                position = self.wal.append_graph(cmd.update)
        except ValueError as exc:
            raise InvalidInput(f"cannot log the request: {exc}") from None
        with self._lock:
            self._unapplied.append(position)
        cmd.future.add_done_callback(self._applied)

    def _applied(self, _fut: Future[Any]) -> None:
        with self._lock:
            self._unapplied.popleft()

    def covered(self) -> Any:
        """Log position a checkpoint of the current map covers up to (call under the lock)."""
        with self._lock:
            return self._unapplied[0] if self._unapplied else self.wal.position()
