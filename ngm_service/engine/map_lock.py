"""The lock between the query thread and the worker: queries first, writers in short bursts.

SDF and status queries run on their own thread, concurrently with the worker's training
forward/backward passes, which only read the map. Everything that changes the map (ingest, a
graph update, the optimizer's write-back of a training step, reset) and the worker's slow
queries (which share the spatial index) hold the lock. A waiting query goes before a waiting
writer: the worker takes the lock for every unit of work, and a plain ``threading.Lock``
(no fairness) would let it take the lock again and again while a query waits. A writer that
has waited ``max_writer_wait_s`` goes next, so a stream of queries cannot stall training and
ingest forever.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager


class MapLock:
    """Mutual exclusion with priority for readers that must answer fast (not reentrant).

    Args:
        max_writer_wait_s: Longest time a writer yields to waiting queries.
    """

    def __init__(self, max_writer_wait_s: float = 0.05) -> None:
        self.max_writer_wait_s = max_writer_wait_s
        self._cond = threading.Condition(threading.Lock())
        self._held = False
        self._queries_waiting = 0
        self._writer_due = False

    @contextmanager
    def query(self) -> Iterator[None]:
        """Hold the map for a query; goes before writers that wait."""
        with self._cond:
            self._queries_waiting += 1
            try:
                while self._held or self._writer_due:
                    self._cond.wait()
            finally:
                self._queries_waiting -= 1
            self._held = True
        try:
            yield
        finally:
            self._release()

    @contextmanager
    def write(self) -> Iterator[None]:
        """Hold the map for a change (or a slow query); waits while queries wait."""
        due_s = time.monotonic() + self.max_writer_wait_s
        with self._cond:
            while self._held or (self._queries_waiting and not self._writer_due):
                left = due_s - time.monotonic()
                if left <= 0 and not self._writer_due:
                    self._writer_due = True  # queries arriving now wait for this writer
                    continue
                self._cond.wait(None if self._writer_due else left)
            self._held, self._writer_due = True, False
        try:
            yield
        finally:
            self._release()

    def _release(self) -> None:
        with self._cond:
            self._held = False
            self._cond.notify_all()
