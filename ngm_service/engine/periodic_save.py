"""``PeriodicSave``: a checkpoint every ``storage.checkpoint_interval_s`` while the map changes,
so that a restart replays a short log tail and (with ``wal_compaction``) the log stays bounded.

A failed save (disk full) is logged and tried again at the next interval; the previous
checkpoints and the log stay intact meanwhile.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from ngm_service.core.errors import NgmServiceError

logger = logging.getLogger(__name__)


class PeriodicSave:
    """A thread that calls ``save()`` every ``interval_s`` when ``version()`` moved on.

    Args:
        interval_s: Seconds between two checks.
        version: The map version now (any thread).
        save: Writes a checkpoint through the engine's queue; returns its path.
    """

    def __init__(
        self, interval_s: float, version: Callable[[], int], save: Callable[[], str]
    ) -> None:
        self.interval_s = interval_s
        self._version = version
        self._save = save
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.saved_version: int | None = None

    def start(self) -> None:
        """Start the thread (the first check is one interval from now)."""
        self.saved_version = self._version()
        self._thread = threading.Thread(target=self._run, name="ngm-checkpoints", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread (a save in progress finishes first)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.save_if_changed()

    def save_if_changed(self) -> str | None:
        """Write a checkpoint when the map changed since the last one; its path, else None."""
        version = self._version()
        if version == self.saved_version:
            return None
        try:
            path = self._save()
        except NgmServiceError as exc:  # disk full, shutting down, busy: try again later
            logger.warning("periodic checkpoint not written: %s", exc)
            return None
        self.saved_version = version
        logger.info("periodic checkpoint %s (map version %d)", path, version)
        return path
