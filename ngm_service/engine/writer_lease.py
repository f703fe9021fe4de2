"""``WriterLease``: one front-end writes a map at a time (docs/protocol.md, "One writer").

The first writer to send a keyframe or graph update takes the map's lease. It keeps it while
its liveliness token (``ngm/<map>/writer/<writer_id>``, declared by ``NgmClient``) is up, and
``hold_s`` after the token went or after its last ingest, whichever is later, so that a Wi-Fi
drop of the writer does not hand the map to another one. Meanwhile every other writer's ingest
is refused with ``Conflict`` (CONFLICT on the wire): two writers never mix their keyframe ids
and graph seqs into one graph. Writers that send no id count as one writer, ``anonymous``.

With a data dir the holder is kept in ``<data_dir>/writer.json``, so a restarted service
gives the lease back to the writer that had it (which gets ``hold_s`` to come back).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

from ngm_service.core.errors import Conflict

logger = logging.getLogger(__name__)

ANONYMOUS = "anonymous"
"""The writer id of requests that carry none."""


class WriterLease:
    """Who may write a map now.

    Args:
        hold_s: How long the lease outlives its holder's token and its last ingest.
        path: Where the holder is kept across restarts (None: memory only).
    """

    def __init__(self, hold_s: float, path: Path | None = None) -> None:
        self.hold_s = hold_s
        self._path = path
        self._lock = threading.Lock()
        self.holder: str | None = None
        self._present: set[str] = set()  # writers whose liveliness token is up
        self._last_s = float("-inf")  # last ingest of the holder, or its token going
        self._load()

    def claim(self, writer: str | None, now_s: float | None = None) -> None:
        """Take or renew the lease for ``writer`` before one of its requests is admitted.

        Raises:
            Conflict: Another writer holds the lease; names it and when it frees.
        """
        writer = writer or ANONYMOUS
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            if self.holder not in (None, writer) and self._held(now):
                raise Conflict(
                    f"writer {writer!r} refused: this map is written by {self.holder!r}; one "
                    "writer per map (its lease ends "
                    + (
                        "when its session closes"
                        if self.holder in self._present
                        else f"in {self._last_s + self.hold_s - now:.1f} s"
                    )
                    + f" + {self.hold_s:.3g} s)"
                )
            if self.holder != writer:
                logger.info("writer lease: %r takes the map (was %r)", writer, self.holder)
                self.holder = writer
                self._save()
            self._last_s = now

    def presence(self, writer: str, up: bool, now_s: float | None = None) -> None:
        """A writer's liveliness token appeared (``up``) or went (from the transport)."""
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            if up:
                self._present.add(writer)
            else:
                self._present.discard(writer)
            if writer == self.holder:
                self._last_s = max(self._last_s, now)

    def _held(self, now: float) -> bool:
        return self.holder in self._present or now - self._last_s <= self.hold_s

    def _load(self) -> None:
        if self._path is None or not self._path.is_file():
            return
        try:
            holder = json.loads(self._path.read_text())["holder"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            logger.warning("ignoring unreadable writer lease %s: %s", self._path, exc)
            return
        if isinstance(holder, str) and holder:
            self.holder = holder
            self._last_s = time.monotonic()  # its hold_s to come back starts now
            logger.info("writer lease of %r restored from %s", holder, self._path)

    def _save(self) -> None:
        if self._path is None:
            return
        from ngm_service.storage.data_dir import open_private

        temp = self._path.with_suffix(".tmp")
        try:
            with open_private(temp) as file:  # 0600 from the start, whatever the umask
                file.write(json.dumps({"holder": self.holder}).encode())
            os.replace(temp, self._path)
        except OSError as exc:  # the lease still holds in memory; only a restart forgets it
            logger.warning("writer lease not saved to %s: %s", self._path, exc)
