"""Sending ``ngm-slam``'s keyframes and graph updates on a thread of their own, in order.

``NgmClient.add_keyframe`` returns once the service has stored the keyframe: a round trip of
tens of milliseconds on loopback, longer while the service is busy. Sent from the tracking
loop, every keyframe (a quarter of the frames of a fast camera) took that time from the
frames after it and made the tracker fall behind the camera. Here the tracker hands the
sends to a worker thread and goes on; they leave in the order given (a graph update never
overtakes the keyframes it moves), at most ``max_pending`` wait (a service that cannot keep
up slows the tracker down rather than fill the memory), and a send that failed for good is
raised to the tracker at its next hand-over or at ``close``.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

_STOP = object()


class OrderedSender:
    """Run calls in order on a daemon thread.

    Args:
        max_pending: Calls waiting at most; ``submit`` blocks beyond.

    Attributes:
        sent: Calls done; send_s: their duration; blocked_s: time ``submit`` waited for room.
    """

    def __init__(self, max_pending: int = 8) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending must be at least 1, got {max_pending}")
        self._queue: queue.Queue[Any] = queue.Queue(max_pending)
        self._error: BaseException | None = None
        self.sent, self.send_s, self.blocked_s = 0, 0.0, 0.0
        self._thread = threading.Thread(target=self._run, name="ngm-slam-send", daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)``; raises the error of an earlier call that failed."""
        self._raise_error()
        t0 = time.perf_counter()
        self._queue.put((fn, args))
        self.blocked_s += time.perf_counter() - t0

    def close(self, timeout_s: float | None = None) -> None:
        """Wait for the queued calls (at most ``timeout_s``), stop the thread, and raise the
        error of a call that failed.

        Raises:
            TimeoutError: Calls were still running after ``timeout_s``.
        """
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise TimeoutError(f"keyframes still being sent after {timeout_s} s")
        self._raise_error()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if self._error is not None:
                continue  # after a failure nothing more is sent: later calls assume it landed
            fn, args = item
            t0 = time.perf_counter()
            try:
                fn(*args)
            except BaseException as exc:  # handed to the tracker at its next submit
                self._error = exc
            self.send_s += time.perf_counter() - t0
            self.sent += 1
