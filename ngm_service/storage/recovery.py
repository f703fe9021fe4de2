"""Start-up recovery: the newest valid checkpoint plus the log records it does not cover.

Layout under the service's data dir: ``wal/`` (segments) and ``checkpoints/``. Recovery never
raises for damaged files; everything it skipped is in `RecoveredState.warnings`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ngm_service.storage.checkpoint import CheckpointMeta, load_latest_checkpoint
from ngm_service.storage.wal import Position, Record, WalError, WriteAheadLog

WAL_SUBDIR = "wal"
CHECKPOINT_SUBDIR = "checkpoints"


@dataclass
class RecoveredState:
    """What start-up has to rebuild the map from.

    Attributes:
        checkpoint_state: State dict of the newest valid checkpoint, or None (start empty).
        meta: Its metadata (config hash and schema version to check), or None.
        tail_records: Log records after the checkpoint's position, in append order: apply
            them as if they had just arrived (without acknowledging them again).
        warnings: Everything skipped (bad checkpoints, damaged records, missing segments).
        wal_end: Position after the last good record of the tail (the checkpoint's position
            when the tail is empty; None when both are).
    """

    checkpoint_state: dict[str, Any] | None
    meta: CheckpointMeta | None
    tail_records: list[Record]
    warnings: list[str] = field(default_factory=list)
    wal_end: Position | None = None

    @property
    def covered_until(self) -> Position | None:
        """Log position the checkpoint covers up to: ``wal.replay(before=...)`` gives the
        records already in the checkpoint (e.g. to refill the keyframe store's images)."""
        return self.meta.wal_position if self.meta is not None else None


def wal_dir(data_dir: Path | str) -> Path:
    """Folder of the write-ahead log in a data dir."""
    return Path(data_dir) / WAL_SUBDIR


def checkpoint_dir(data_dir: Path | str) -> Path:
    """Folder of the checkpoints in a data dir."""
    return Path(data_dir) / CHECKPOINT_SUBDIR


def recover(
    data_dir: Path | str,
    *,
    wal: WriteAheadLog | None = None,
    map_location: str = "cpu",
    repair: bool = True,
) -> RecoveredState:
    """Load the newest valid checkpoint and the log tail after it.

    Args:
        data_dir: The service's data dir (may be empty or missing).
        wal: The log the service will append to (left open); one is opened and closed
            here when None.
        map_location: Device for the checkpoint's tensors.
        repair: Cut damaged log tails afterwards (what replay skipped), so later starts do
            not warn again; skipped with a warning if another process holds the log.

    Returns:
        The recovered state; its tail holds every record acknowledged after the checkpoint.
    """
    warnings: list[str] = []
    loaded = load_latest_checkpoint(
        checkpoint_dir(data_dir), map_location=map_location, warnings=warnings
    )
    state, meta = loaded if loaded is not None else (None, None)
    start = meta.wal_position if meta is not None else None
    log = wal if wal is not None else WriteAheadLog(wal_dir(data_dir))
    try:
        _warn_if_compacted_past(log, start, warnings)
        tail = list(log.replay(after=start))
        report = log.last_replay
        assert report is not None
        warnings.extend(report.warnings)
        if repair and report.damaged:
            _repair(log, report.damaged, warnings)
        end = report.end if report.end is not None else start
    finally:
        if wal is None:
            log.close()
    return RecoveredState(state, meta, tail, warnings, end)


def _warn_if_compacted_past(
    log: WriteAheadLog, start: Position | None, warnings: list[str]
) -> None:
    """Segments the checkpoint does not cover must all still be there."""
    indices = log.segment_indices()
    first_needed = start.segment if start is not None else 1
    if indices and indices[0] > first_needed:
        warnings.append(
            f"log segments {first_needed}..{indices[0] - 1} are gone but not covered by the "
            "loaded checkpoint (compacted past it?): records in them are lost"
        )


def _repair(log: WriteAheadLog, damaged: list[Position], warnings: list[str]) -> None:
    try:
        log.truncate_corrupt_tail(damaged)
    except WalError as exc:
        warnings.append(f"did not cut the damaged log tail: {exc}")
