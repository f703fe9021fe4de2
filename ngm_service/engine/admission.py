"""``Admission``: the checks an ingest command passes before it is acknowledged, in order.

1. the writer lease (another front-end writing the map: CONFLICT, ``engine.writer_lease``);
2. dedupe (a stored id, or a graph seq not newer than one accepted, is a duplicate: neither
   logged nor queued again; a resend of one in flight gets the same future);
3. the graph update names only known keyframes, a keyframe has the map's image size;
4. the write-ahead log append (fsynced; disk full: ``StorageFailed``), then the queue.

Only then may the transport acknowledge (``ack="accepted"``: now; ``applied``: once stored).
"""

from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from typing import Any

from ngm_service.core.errors import Overloaded
from ngm_service.engine.commands import (
    Accepted,
    ApplyGraphUpdate,
    Command,
    IngestKeyframe,
    Lanes,
    ResetMap,
    ingest_key,
    log_failed_ingest,
)
from ngm_service.engine.image_size import ImageSizeRule
from ngm_service.engine.journal import Journal
from ngm_service.engine.ledger import IngestLedger
from ngm_service.engine.writer_lease import WriterLease

RESERVED_INGEST_SLOTS = 2
"""Ingest-queue room beyond ``ingest_queue_size`` that only save and reset may use, so that
a front-end keeping the queue full never starves the periodic checkpoint."""


def enqueue(lanes: Lanes, cmd: Command) -> None:
    """Put ``cmd`` on its lane and wake the worker.

    Raises:
        Overloaded: The lane's queue is full.
    """
    try:
        lanes.of(cmd.lane).put_nowait(cmd)
    except queue.Full:
        raise Overloaded(f"the {cmd.lane.value} queue is full") from None
    lanes.wake.set()


class Admission:
    """Admits ingest-lane commands (keyframes, graph updates, save, reset) of one engine.

    Args:
        lanes: The engine's queues.
        journal: The data dir's log and checkpoints (None: in memory only).
        lease: Who may write the map.
        acks_on_accept: Resolve an admitted keyframe or update at once (``ack="accepted"``
            in continuous mode) instead of once the mapper stored it.
        ingest_limit: Keyframes and graph updates queued at most (``ingest_queue_size``);
            the queue holds ``RESERVED_INGEST_SLOTS`` more for save and reset.
    """

    def __init__(
        self,
        lanes: Lanes,
        journal: Journal | None,
        lease: WriterLease,
        *,
        acks_on_accept: bool,
        ingest_limit: int,
    ) -> None:
        self.ingest_limit = ingest_limit
        self.lanes = lanes
        self.journal = journal
        self.lease = lease
        self.acks_on_accept = acks_on_accept
        self.ledger = IngestLedger()
        self.image_size = ImageSizeRule()
        self.lock = threading.Lock()

    def admit(self, cmd: Command) -> Future[Any]:
        """Run the checks of the module docstring and queue ``cmd``; its future (or that of
        the same ingest already in flight, or an already resolved duplicate)."""
        key = ingest_key(cmd)
        ledger = self.ledger
        with self.lock:
            if isinstance(cmd, IngestKeyframe | ApplyGraphUpdate):
                self.lease.claim(cmd.writer)
            if key is not None and self._is_stale(key):
                return _resolved(Accepted(key[1], True))
            if isinstance(cmd, ApplyGraphUpdate):
                ledger.check_known(cmd.update)  # before the log: a refused seq stays free
            if isinstance(cmd, IngestKeyframe) and (key is None or key not in ledger.in_flight):
                self.image_size.check(cmd.keyframe.depth_m)  # before the log and the ack
            if key is not None and self.acks_on_accept:
                return self._accept(cmd, key)
            if key is not None and key in ledger.in_flight:
                return ledger.in_flight[key]
            self._log(cmd)
            enqueue(self.lanes, cmd)
            if isinstance(cmd, ResetMap):
                ledger.reset()
                self.image_size.reset()
            if key is not None:
                ledger.track(key, cmd.future, self.lock)
        return cmd.future

    def _is_stale(self, key: tuple[str, int]) -> bool:
        """An id already stored, or a graph seq not newer than one accepted (caller locks)."""
        if self.ledger.is_stale_graph(key):
            return True
        return self.ledger.is_accepted(key) and not self.acks_on_accept

    def _log(self, cmd: Command) -> None:
        """Check the queue has room, then make an ingest command durable before it is queued
        (caller holds the lock)."""
        if ingest_key(cmd) is None:
            return  # save and reset may use the reserved room
        if self.lanes.ingest.qsize() >= self.ingest_limit:
            raise Overloaded("the ingest queue is full")
        if self.journal is not None:
            self.journal.append(cmd)

    def _accept(self, cmd: Command, key: tuple[str, int]) -> Future[Any]:
        """Log, queue and resolve at once (``ack="accepted"``); caller holds the lock."""
        duplicate = self.ledger.is_accepted(key)
        if not duplicate:
            self._log(cmd)
            enqueue(self.lanes, cmd)
            self.ledger.mark(key)
            cmd.future.add_done_callback(log_failed_ingest)
        return _resolved(Accepted(key[1], duplicate))


def _resolved(result: Any) -> Future[Any]:
    fut: Future[Any] = Future()
    fut.set_result(result)
    return fut
