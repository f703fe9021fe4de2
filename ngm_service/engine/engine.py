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
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Any

from ngm_service.core.errors import DeadlineExceeded, NotReady, Overloaded
from ngm_service.core.thread_dump import log_busy_thread
from ngm_service.core.types import MeshResult
from ngm_service.engine.admission import RESERVED_INGEST_SLOTS, Admission, enqueue
from ngm_service.engine.commands import (
    Command,
    ExtractMesh,
    IngestKeyframe,
    Lane,
    Lanes,
    MapperLike,
    QueueDepths,
    SaveMap,
    SetFramePose,
    fail_pending,
)
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.journal import Journal
from ngm_service.engine.map_lock import MapLock
from ngm_service.engine.mesh_bytes import MeshEncoder, encode_mesh
from ngm_service.engine.periodic_save import PeriodicSave
from ngm_service.engine.query_thread import QueryThread
from ngm_service.engine.slow_jobs import check_cost, mesh_cells
from ngm_service.engine.warm_up import WarmUp
from ngm_service.engine.worker import EventCallback, Worker
from ngm_service.engine.writer_lease import WriterLease
from ngm_service.storage.config import StorageConfig

logger = logging.getLogger(__name__)

MEMORY_CHECK_S = 0.5
"""Longest age of the memory reading a keyframe is admitted on."""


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
        storage: Log segment size, checkpoints kept, periodic checkpoints and log compaction
            (defaults of ``StorageConfig`` when None).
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
        mesh_encoder: MeshEncoder | None = None,
        config_hash: str = "",
        storage: StorageConfig | None = None,
    ) -> None:
        self.cfg = cfg
        self._mesh_encoder = mesh_encoder
        storage = storage or StorageConfig()
        self._journal = (
            Journal(data_dir, storage, config_hash, log_ingest=cfg.journal)
            if data_dir is not None
            else None
        )
        self.device = device
        self.data_dir = data_dir
        self._lanes = Lanes(
            fast=queue.Queue(cfg.query_queue_size),
            slow=queue.Queue(cfg.slow_queue_size),
            ingest=queue.Queue(cfg.ingest_queue_size + RESERVED_INGEST_SLOTS),
            wake=threading.Event(),
        )
        save = self._journal.write_checkpoint if self._journal is not None else None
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
            QueryThread.from_config(self._worker, self._lanes, lock, cfg)
            if cfg.query_thread
            else None
        )
        if cfg.query_thread:
            mapper.write_guard = lock.write  # the optimizer's write-back of each step
        self.faults = self._worker.faults  # a device fault stops it all (engine.device_fault)
        self.faults.add_listener(lambda _: self._halt())
        self._stop = threading.Event()
        self._drain = threading.Event()
        self._thread: threading.Thread | None = None
        self._accepting = False
        lease_file = None if data_dir is None else Path(data_dir) / "writer.json"
        self._admission = Admission(
            self._lanes,
            self._journal,
            WriterLease(cfg.writer_lease_s, lease_file),
            acks_on_accept=cfg.ack == "accepted" and cfg.mode == "continuous",
            ingest_limit=cfg.ingest_queue_size,
        )
        self._periodic = (
            PeriodicSave(
                storage.checkpoint_interval_s,
                lambda: self.map_version,
                lambda: self.call(SaveMap(), timeout_s=cfg.slow_query_timeout_s),
            )
            if data_dir is not None
            else None
        )

    @property
    def warm_up(self) -> WarmUp:
        """The background compiles since the start; set ``expected_s`` and ``on_done`` before
        ``start`` (``engine.warm_up``)."""
        return self._worker.warm_up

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
        if self._periodic is not None:
            self._periodic.start()

    def stop(self, timeout_s: float | None = None) -> None:
        """Stop accepting, finish queued work, write a checkpoint (if configured), stop.

        Args:
            timeout_s: Longest wait for all of it (default ``cfg.stop_timeout_s``); what is
                left queued fails with NotReady, and a worker still busy then is left to the
                process's exit (the write-ahead log has the data; the log says where it was).
        """
        self._accepting = False
        if self._thread is None:
            return
        deadline = time.monotonic() + (self.cfg.stop_timeout_s if timeout_s is None else timeout_s)
        if self._periodic is not None:
            self._periodic.stop()
        self._drain.set()
        self._lanes.wake.set()
        self._thread.join(_left(deadline))
        if self._queries is not None:
            self._queries.join(min(5.0, _left(deadline)))
        self._stop.set()
        self._lanes.wake.set()
        self._thread.join(min(5.0, _left(deadline)))
        failed = fail_pending(self._lanes, NotReady("the service is shutting down"))
        if failed:
            logger.warning("shutdown: %d queued commands were not run", failed)
        busy = self._thread.is_alive()
        if busy:  # the journal stays open: the worker may still be writing a checkpoint
            log_busy_thread(self._thread, "shutdown: the engine worker is still busy")
        self._thread = None
        if self._journal is not None and not busy:
            self._journal.close()

    def _halt(self) -> None:
        self._accepting = False
        self._stop.set()
        self._lanes.wake.set()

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
        if self.faults.tripped:  # the device state is not to be trusted: the log has it all
            return
        if self._drain.is_set() and self._journal is not None and self.cfg.checkpoint_on_shutdown:
            try:
                path = self._journal.write_checkpoint(self._worker.mapper.state_dict())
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
            Conflict: Another writer holds the map's writer lease (``engine.writer_lease``).
            InvalidInput: A mesh or render beyond its cost bound (``engine.max_render_cost``,
                ``engine.max_mesh_cells``; ``engine.slow_jobs.check_cost``).
            StorageFailed: The write-ahead log could not store the keyframe or update (disk
                full); nothing was queued.
        """
        if not self.running:
            raise NotReady("the engine is not running")
        if isinstance(cmd, SetFramePose):
            self._lanes.put_frame(cmd)
            return cmd.future
        if isinstance(cmd, IngestKeyframe):  # BUSY now rather than out of memory later
            self._worker.check_memory_if_older(MEMORY_CHECK_S)
            if self._worker.memory_warning is not None:
                raise Overloaded(self._worker.memory_warning)
        if cmd.lane is Lane.SLOW:  # refuse what would hold the worker for minutes
            check_cost(self._worker.mapper, cmd, self.cfg, self._worker.spheres)
        if cmd.lane is not Lane.INGEST:
            enqueue(self._lanes, cmd)
            return cmd.future
        return self._admission.admit(cmd)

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
            cmd.abandoned = True  # one running in units is dropped before its next unit
            fut.cancel()
            raise DeadlineExceeded(f"no result within {timeout_s:.3g} s") from None

    def encode_mesh(self, mesh: MeshResult, fmt: str) -> bytes:
        """Encode a mesh as a PLY or GLB file, on the caller's thread (not the worker's).

        Raises:
            NotReady: No mesh encoder was configured.
        """
        return encode_mesh(self._mesh_encoder, mesh, fmt)

    def depths(self) -> QueueDepths:
        """Commands waiting per lane (any thread)."""
        return self._lanes.depths()

    @property
    def map_version(self) -> int:
        """Map version after the last command or step the worker ran (any thread)."""
        return self._worker.version

    def writer_presence(self, writer: str, up: bool) -> None:
        """A front-end's writer liveliness token appeared or went (from the transport)."""
        self._admission.lease.presence(writer, up)

    def set_event_callback(self, on_event: EventCallback | None) -> None:
        """Set the callback the worker calls after every change of the map (must not block)."""
        self._worker.on_event = on_event

    def mesh_cells(self, voxel_size_m: float, bounds: Any = None) -> float:
        """Voxels that a mesh request counts against ``engine.max_mesh_cells`` (the space
        within reach of the map's fields and within ``bounds``, over ``voxel_size_m``^3)."""
        return mesh_cells(ExtractMesh(voxel_size_m, bounds), self._worker.spheres)

    @property
    def slow_in_progress(self) -> bool:
        """A mesh or render query is being worked on (any thread; read without a lock)."""
        return self._worker.slow_in_progress

    @property
    def chunked_queries(self) -> int:
        """Big SDF queries being answered chunk by chunk (``engine.sdf_chunks``; any thread)."""
        return 0 if self._queries is None else self._queries.chunked_in_progress

    @property
    def iterations(self) -> int:
        """Training steps run so far (any thread; read without a lock)."""
        return self._worker.iterations

    # ---- checkpoints ----------------------------------------------------------------------

    def checkpoint_dir(self) -> Path | None:
        """Where checkpoints live (``<data_dir>/checkpoints``; None without a data dir)."""
        return None if self._journal is None else self._journal.checkpoint_dir

    def recover(self) -> int:
        """Rebuild the map from the data dir before ``start``: newest checkpoint + log tail.

        Returns:
            How many logged keyframes and graph updates were replayed after the checkpoint.
        """
        if self._thread is not None:
            raise RuntimeError("recover before starting the engine")
        from ngm_service.engine.restore import recover_worker

        return recover_worker(self._journal, self._worker, self._admission)


def _left(deadline: float) -> float:
    return max(0.0, deadline - time.monotonic())
