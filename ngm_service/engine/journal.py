"""``Journal``: what makes the map durable: the write-ahead log every keyframe and graph update
is appended to before it is acknowledged, the checkpoints of the whole map, and log
compaction once the kept checkpoints cover a segment.

A failed write (disk full, I/O error) raises ``StorageFailed``: the request is then neither
queued nor acknowledged, and nothing already stored is touched.
"""

from __future__ import annotations

import errno
import logging
import threading
from collections import deque
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from ngm_service.core.errors import InvalidInput, StorageFailed
from ngm_service.engine.commands import ApplyGraphUpdate, Command, IngestKeyframe
from ngm_service.storage.config import StorageConfig

logger = logging.getLogger(__name__)

CHECKPOINT_SCHEMA = 1
"""Layout version of the mapper state written into checkpoints."""


def describe_os_error(exc: OSError) -> str:
    """``"No space left on device (ENOSPC)"``: the reason of a failed write, for a reply."""
    name = errno.errorcode.get(exc.errno or 0, "")
    reason = exc.strerror or str(exc)
    return f"{reason} ({name})" if name else reason


class Journal:
    """The data dir's write-ahead log and checkpoints, for one engine.

    Args:
        data_dir: The service's data dir.
        storage: Segment size, checkpoints kept and compaction (``StorageConfig``).
        config_hash: Hash of the settings, stored with each checkpoint.
        log_ingest: Append ingest to the write-ahead log (``EngineConfig.journal``); without
            it only checkpoints are written.
    """

    def __init__(
        self, data_dir: Path, storage: StorageConfig, config_hash: str, *, log_ingest: bool
    ) -> None:
        from ngm_service.storage.recovery import checkpoint_dir, wal_dir
        from ngm_service.storage.wal import WriteAheadLog

        self.data_dir = data_dir
        self.storage = storage
        self.checkpoint_dir = checkpoint_dir(data_dir)
        self.config_hash = config_hash
        self.wal = (
            WriteAheadLog(wal_dir(data_dir), segment_max_bytes=storage.wal_segment_max_bytes)
            if log_ingest
            else None
        )
        self._unapplied: deque[Any] = deque()
        self._lock = threading.Lock()  # no append between reading the position and saving

    # ---- the log --------------------------------------------------------------------------

    def append(self, cmd: Command) -> None:
        """Append a keyframe or graph update (written and fsynced) before it is queued.

        Raises:
            InvalidInput: The record cannot be encoded (nothing written).
            StorageFailed: The write or fsync failed (not durable: do not acknowledge).
        """
        if self.wal is None:
            return
        with self._lock:
            try:
                if isinstance(cmd, IngestKeyframe):
                    position = self.wal.append_keyframe(cmd.keyframe)
                else:
                    assert isinstance(cmd, ApplyGraphUpdate)
                    position = self.wal.append_graph(cmd.update)
            except ValueError as exc:
                raise InvalidInput(f"cannot log the request: {exc}") from None
            except OSError as exc:
                what = "keyframe" if isinstance(cmd, IngestKeyframe) else "graph update"
                raise StorageFailed(
                    f"{what} not stored: writing the write-ahead log in {self.wal.directory} "
                    f"failed: {describe_os_error(exc)}; nothing was acknowledged, queries go "
                    "on; retry once the data dir has space again"
                ) from None
            self._unapplied.append(position)
        cmd.future.add_done_callback(self._applied)

    def _applied(self, _fut: Future[Any]) -> None:
        with self._lock:
            self._unapplied.popleft()

    def covered(self) -> Any:
        """Log position a checkpoint of the current map covers up to (call under the lock)."""
        assert self.wal is not None
        return self._unapplied[0] if self._unapplied else self.wal.position()

    def close(self) -> None:
        """Close the log (its lock file is released)."""
        if self.wal is not None:
            self.wal.close()

    # ---- checkpoints ----------------------------------------------------------------------

    def write_checkpoint(self, state: dict[str, Any]) -> Path:
        """Save ``state`` (taken on the worker, nothing applied since) as the newest
        checkpoint, prune old ones, and compact the log when configured.

        Raises:
            StorageFailed: The checkpoint could not be written; the previous checkpoints and
                the log are untouched.
        """
        from ngm_service.storage.checkpoint import save_checkpoint

        with self._lock:
            position = None if self.wal is None else self.covered()
        try:
            path = save_checkpoint(
                self.checkpoint_dir,
                state,
                wal_position=position,
                config_hash=self.config_hash,
                schema_version=CHECKPOINT_SCHEMA,
                keep=self.storage.checkpoints_kept,
            )
        except OSError as exc:
            raise StorageFailed(
                f"checkpoint not written to {self.checkpoint_dir}: {describe_os_error(exc)}; "
                "the previous checkpoints and the write-ahead log are intact"
            ) from None
        self._compact()
        return path

    def _compact(self) -> None:
        """Delete log segments that every kept checkpoint covers (``wal_compaction``)."""
        if self.wal is None or not self.storage.wal_compaction:
            return
        from ngm_service.storage.checkpoint import oldest_retained_position

        upto = oldest_retained_position(self.checkpoint_dir)
        if upto is None:
            return
        try:
            removed = self.wal.compact(upto)
        except OSError as exc:  # the next checkpoint tries again; nothing is lost
            logger.warning("log compaction failed: %s", describe_os_error(exc))
            return
        if removed:
            logger.info("log compaction removed %d segments before %s", len(removed), upto)
