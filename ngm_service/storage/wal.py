"""Write-ahead log of acknowledged keyframes and graph updates (format: docs/storage.md).

Each append returns only after its record is written and fsynced, so the engine may acknowledge
it. Replay stops at the first damaged record of a segment with a logged warning, never an
exception: a torn tail after a crash is expected, not an error.
"""

from __future__ import annotations

import fcntl
import logging
import os
import re
import struct
import threading
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

from ngm_service.core.types import GraphUpdate, Keyframe
from ngm_service.storage.data_dir import private_dir
from ngm_service.storage.records import (
    KIND_GRAPH,
    KIND_KEYFRAME,
    KeyframeCodec,
    decode_payload,
    encode_graph,
)
from ngm_service.storage.wal_format import (
    CRC_COVERED,
    FORMAT_VERSION,
    RECORD_HEADER,
    RECORD_MAGIC,
    SEGMENT_HEADER,
    SEGMENT_MAGIC,
    Frame,
    Position,
    Record,
    RecordKind,
    ReplayReport,
    WalError,
    fsync_dir,
    read_segment,
    write_all,
)

__all__ = [  # the framing lives in storage.wal_format; its names stay importable from here
    "FORMAT_VERSION",
    "KIND_GRAPH",
    "KIND_KEYFRAME",
    "RECORD_HEADER",
    "RECORD_MAGIC",
    "SEGMENT_HEADER",
    "SEGMENT_MAGIC",
    "Position",
    "Record",
    "RecordKind",
    "ReplayReport",
    "WalError",
    "WriteAheadLog",
    "fsync_dir",
]

_log = logging.getLogger(__name__)

# what decoding a record with a good checksum can still raise (written by a buggy version)
_DECODE_ERRORS = (ValueError, KeyError, TypeError, IndexError, struct.error, zlib.error)
_SEGMENT_NAME = re.compile(r"^wal-(\d{6,})\.log$")
_KIND_NAMES: dict[int, RecordKind] = {KIND_KEYFRAME: "keyframe", KIND_GRAPH: "graph"}


class WriteAheadLog:
    """Append-only, segmented, checksummed log in one directory.

    A process appends to a fresh segment of its own (opened at its first append), so a torn
    tail left by a crash is never followed by new records in the same file. One process at a
    time may append (an flock on ``wal.lock``); reading needs no lock.

    Args:
        directory: Folder of the segments; created if missing.
        segment_max_bytes: A segment is closed and a new one started once it is this large.
        compress_workers: Threads that compress depth while the caller compresses colour.
    """

    def __init__(
        self, directory: Path | str, *, segment_max_bytes: int = 64 << 20, compress_workers: int = 1
    ) -> None:
        self.directory = private_dir(directory)  # 0700; segments are 0600 (camera images)
        self.segment_max_bytes = segment_max_bytes
        self.last_replay: ReplayReport | None = None
        self._lock = threading.Lock()
        self._codec = KeyframeCodec(compress_workers)
        self._fd: int | None = None
        self._lock_fd: int | None = None
        self._segment = 0
        self._offset = 0

    # -- appending ------------------------------------------------------------------------

    def append_keyframe(self, keyframe: Keyframe) -> Position:
        """Append a keyframe durably (written and fsynced before return); its start position.

        Raises:
            ValueError: Images of the wrong dtype or shape, or non-finite metadata; nothing
                was written.
            OSError: The write or fsync failed; the record is not durable (do not ack).
        """
        return self._append(KIND_KEYFRAME, self._codec.encode_keyframe(keyframe))

    def append_graph(self, update: GraphUpdate) -> Position:
        """Append a graph update durably (written and fsynced before return); its start."""
        return self._append(KIND_GRAPH, encode_graph(update))

    def position(self) -> Position:
        """Where the next record will start; every record appended later is at or after it.

        A checkpoint records this (taken with no append in between) as how far it covers.
        """
        with self._lock:
            if self._fd is not None and self._offset < self.segment_max_bytes:
                return Position(self._segment, self._offset)
            return Position(max(self.segment_indices(), default=0) + 1, 0)

    def _append(self, kind: int, payload: bytes) -> Position:
        prefix = RECORD_HEADER.pack(RECORD_MAGIC, FORMAT_VERSION, kind, 0, len(payload), 0)
        crc = zlib.crc32(payload, zlib.crc32(prefix[:CRC_COVERED]))
        header = RECORD_HEADER.pack(RECORD_MAGIC, FORMAT_VERSION, kind, 0, len(payload), crc)
        with self._lock:
            if self._fd is None or self._offset >= self.segment_max_bytes:
                self._roll()
            assert self._fd is not None
            start = Position(self._segment, self._offset)
            try:
                write_all(self._fd, header + payload)
                os.fsync(self._fd)  # durable before the caller acknowledges
            except BaseException:
                # The segment may now end in a partial record, and after a failed fsync its
                # cached pages cannot be trusted: later records go to a new segment.
                os.close(self._fd)
                self._fd = None
                raise
            self._offset += len(header) + len(payload)
            return start

    def _roll(self) -> None:
        self._take_lock()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._segment = max(self.segment_indices(), default=0) + 1
        path = self._segment_path(self._segment)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o600)
        try:
            write_all(fd, SEGMENT_HEADER.pack(SEGMENT_MAGIC, FORMAT_VERSION, 0))
            os.fsync(fd)
            fsync_dir(self.directory)  # the new file's name must survive a crash too
        except BaseException:
            # e.g. disk full: a segment without its header would swallow the records written
            # after it (replay skips it as damaged), so it goes and the next append retries
            os.close(fd)
            path.unlink(missing_ok=True)
            raise
        self._fd = fd
        self._offset = SEGMENT_HEADER.size

    def _take_lock(self) -> None:
        if self._lock_fd is not None:
            return
        fd = os.open(self.directory / "wal.lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            raise WalError(f"{self.directory} is being written by another process") from exc
        self._lock_fd = fd

    # -- reading --------------------------------------------------------------------------

    def replay(
        self, after: Position | None = None, before: Position | None = None
    ) -> Iterator[Record]:
        """Yield the good records at or after ``after`` and before ``before``, in order.

        Damage (bad checksum, short read, garbage) ends that segment's replay with a warning
        and replay goes on with the next segment; see `last_replay` for what was found.
        """
        report = self.last_replay = ReplayReport()
        for frame in self._frames(report, after, before):
            try:
                value = decode_payload(frame.kind, frame.payload)
            except _DECODE_ERRORS as exc:
                report.warn(f"skipped undecodable record at {frame.position}: {exc}")
                continue
            if value is None:
                report.warn(f"skipped record of unknown kind {frame.kind} at {frame.position}")
                continue
            yield Record(_KIND_NAMES[frame.kind], frame.position, frame.end, value)

    def read(self, position: Position) -> Record:
        """The record starting at ``position`` (e.g. to read back a spilled keyframe).

        Raises:
            WalError: No intact record starts there.
        """
        report = ReplayReport()
        frame = next(self._frames(report, position, None, quiet=True), None)
        if frame is None or frame.position != position:
            raise WalError(f"no intact record at {position}: {report.warnings}")
        try:
            value = decode_payload(frame.kind, frame.payload)
        except _DECODE_ERRORS as exc:
            raise WalError(f"record at {position} does not decode: {exc}") from exc
        if value is None:
            raise WalError(f"record at {position} has an unknown kind {frame.kind}")
        return Record(_KIND_NAMES[frame.kind], frame.position, frame.end, value)

    def scan(self) -> ReplayReport:
        """Check every record's framing and checksum without decoding it."""
        report = ReplayReport()
        for _ in self._frames(report, None, None):
            pass
        return report

    def truncate_corrupt_tail(self, damaged: Sequence[Position] | None = None) -> int:
        """Cut each damaged segment after its last good record; the bytes removed.

        ``damaged`` is a replay's `ReplayReport.damaged` (saves a scan of the whole log); by
        default the log is scanned. Nothing replay could read is removed. The segment this
        process appends to is never touched (only this process writes it; always intact).

        Raises:
            WalError: Another process holds the log.
        """
        self._take_lock()  # never cut a file another process may be appending to
        removed = 0
        for damage in self.scan().damaged if damaged is None else damaged:
            if damage.segment == self._segment and self._fd is not None:
                continue
            path = self._segment_path(damage.segment)
            size = path.stat().st_size
            with open(path, "r+b") as file:
                if damage.offset < SEGMENT_HEADER.size:  # unreadable header: keep an empty one
                    file.truncate(0)
                    file.write(SEGMENT_HEADER.pack(SEGMENT_MAGIC, FORMAT_VERSION, 0))
                else:
                    file.truncate(damage.offset)
                file.flush()
                os.fsync(file.fileno())
            removed += size - path.stat().st_size
            _log.warning("write-ahead log: cut %d damaged bytes from %s", size, path.name)
        return removed

    def compact(self, upto: Position) -> list[Path]:
        """Delete the segments wholly before ``upto`` (a checkpoint's position); the deleted.

        The newest segment on disk is always kept: segment numbers must never restart, or new
        records would sort before older checkpoints' positions.
        """
        with self._lock:
            indices = self.segment_indices()
            doomed = [i for i in indices[:-1] if i < upto.segment and i != self._segment]
            paths = [self._segment_path(i) for i in doomed]
            for path in paths:
                path.unlink()
            if paths:
                fsync_dir(self.directory)
            return paths

    def segment_indices(self) -> list[int]:
        """Numbers of the segment files present, ascending."""
        names = (_SEGMENT_NAME.match(p.name) for p in self.directory.iterdir())
        return sorted(int(m.group(1)) for m in names if m)

    def _segment_path(self, index: int) -> Path:
        return self.directory / f"wal-{index:06d}.log"

    def _frames(
        self,
        report: ReplayReport,
        after: Position | None,
        before: Position | None,
        *,
        quiet: bool = False,
    ) -> Iterator[Frame]:
        for index in self.segment_indices():
            if (after is not None and index < after.segment) or (
                before is not None and index > before.segment
            ):
                continue
            start = after.offset if after is not None and index == after.segment else 0
            for frame in read_segment(self._segment_path(index), index, start, report, quiet):
                if before is not None and frame.position >= before:
                    return
                report.end, report.records = frame.end, report.records + 1
                yield frame

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        """Close the segment, release the writer lock and the compression threads."""
        with self._lock:
            for fd in (self._fd, self._lock_fd):
                if fd is not None:
                    os.close(fd)
            self._fd = self._lock_fd = None
            self._codec.close()

    def __enter__(self) -> WriteAheadLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
