"""A fault of the accelerator stops the service, so that its supervisor restarts it.

After a device-side assert or an illegal memory access, CUDA's context is broken: every later
kernel fails too, and a checkpoint written from it would hold garbage. So the first such error
(``core.device.is_device_fault``) of any command, training step or query trips the latch: one
CRITICAL log line, the worker stops, the engine refuses new work and writes no checkpoint,
and ``ngm-service serve`` exits with :data:`EXIT_DEVICE_FAULT`. Nothing acknowledged is lost:
the write-ahead log replays at the next start (docs/deployment.md, "Restarts").
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from ngm_service.core.device import is_device_fault

logger = logging.getLogger(__name__)

EXIT_DEVICE_FAULT = 70
"""Exit status of ``serve`` after a device fault (EX_SOFTWARE: restart on failure)."""


class DeviceFaultLatch:
    """Remembers the first device fault and tells the listeners once."""

    def __init__(self) -> None:
        self.fault: BaseException | None = None
        self._listeners: list[Callable[[BaseException], None]] = []
        self._lock = threading.Lock()

    def add_listener(self, fn: Callable[[BaseException], None]) -> None:
        """Call ``fn(exc)`` at the fault (at once when it has happened already)."""
        with self._lock:
            self._listeners.append(fn)
            fault = self.fault
        if fault is not None:
            fn(fault)

    def check(self, exc: BaseException) -> bool:
        """Trip on a device fault (other errors pass); True when ``exc`` was one."""
        if not is_device_fault(exc):
            return False
        with self._lock:
            first = self.fault is None
            if first:
                self.fault = exc
            listeners = list(self._listeners) if first else []
        if first:
            logger.critical(
                "device fault, the service stops (restart it: the write-ahead log replays "
                "every acknowledged keyframe): %s: %s",
                type(exc).__name__,
                exc,
            )
        for fn in listeners:
            fn(exc)
        return True

    @property
    def tripped(self) -> bool:
        """True after a device fault."""
        return self.fault is not None
