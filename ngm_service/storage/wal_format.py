"""On-disk framing of the write-ahead log (format: docs/storage.md).

A segment is a header (magic, format version) and then records, each a header (magic, version,
kind, flags, payload length, crc32 over the header and the payload) and its payload. This module
holds that framing, the positions and records it yields, and the reading of one segment's
intact frames; ``storage.wal.WriteAheadLog`` manages the segments of a directory.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ngm_service.core.errors import NgmServiceError
from ngm_service.core.types import GraphUpdate, Keyframe

# the log's messages keep the logger name they have always had, whichever module writes them
_log = logging.getLogger("ngm_service.storage.wal")

FORMAT_VERSION = 1
SEGMENT_MAGIC = b"NGM-WAL\x00"
SEGMENT_HEADER = struct.Struct("<8sII")  # magic, format version, reserved (0)
RECORD_MAGIC = b"NGMR"
RECORD_HEADER = struct.Struct("<4sBBHII")  # magic, version, kind, flags, payload length, crc32
CRC_COVERED = 12  # header bytes before the crc field; the crc covers them and the payload
_MAX_PAYLOAD_BYTES = 1 << 30  # a larger declared length can only be garbage
RecordKind = Literal["keyframe", "graph"]


class WalError(NgmServiceError):
    """The log cannot be used as asked (locked by another process, unreadable record)."""


@dataclass(frozen=True, order=True)
class Position:
    """A byte position in the log: records are ordered by (segment, offset)."""

    segment: int
    offset: int

    def to_json(self) -> dict[str, int]:
        """Plain dict for checkpoint metadata."""
        return {"segment": self.segment, "offset": self.offset}

    @classmethod
    def from_json(cls, data: dict[str, int]) -> Position:
        """Inverse of `to_json`."""
        return cls(int(data["segment"]), int(data["offset"]))


@dataclass(frozen=True)
class Record:
    """One replayed record: where it starts and ends, and what it holds."""

    kind: RecordKind
    position: Position
    end: Position
    value: Keyframe | GraphUpdate


@dataclass
class ReplayReport:
    """Outcome of a replay or scan, filled in while it runs.

    Attributes:
        end: Position after the last intact record (framing and checksum) seen, or None.
        records: Intact records seen.
        warnings: One line per damaged or skipped record.
        damaged: Start of the damage in each damaged segment (what truncation cuts).
    """

    end: Position | None = None
    records: int = 0
    warnings: list[str] = field(default_factory=list)
    damaged: list[Position] = field(default_factory=list)

    def warn(self, message: str) -> None:
        """Log and keep a warning."""
        _log.warning("write-ahead log: %s", message)
        self.warnings.append(message)


@dataclass(frozen=True)
class Frame:
    """One intact record as read from a segment: where it is, its kind, its raw payload."""

    position: Position
    end: Position
    kind: int
    payload: bytes


def read_segment(
    path: Path, index: int, start: int, report: ReplayReport, quiet: bool
) -> Iterator[Frame]:
    """Yield the intact frames of one segment from ``start``; note where damage begins."""

    def damage(offset: int, why: str) -> None:
        report.damaged.append(Position(index, offset))
        if not quiet:
            report.warn(f"{path.name}: {why} at byte {offset}; the rest of the segment is skipped")

    with open(path, "rb") as file:
        head = file.read(SEGMENT_HEADER.size)
        if len(head) < SEGMENT_HEADER.size or SEGMENT_HEADER.unpack(head)[0] != SEGMENT_MAGIC:
            damage(0, "bad segment header")
            return
        if SEGMENT_HEADER.unpack(head)[1] > FORMAT_VERSION:
            damage(0, f"segment format v{SEGMENT_HEADER.unpack(head)[1]} is newer than ours")
            return
        size = os.fstat(file.fileno()).st_size
        offset = max(start, SEGMENT_HEADER.size)
        file.seek(offset)
        while offset < size:
            header = file.read(RECORD_HEADER.size)
            if len(header) < RECORD_HEADER.size:
                damage(offset, "truncated record header")
                return
            magic, _version, kind, _flags, length, crc = RECORD_HEADER.unpack(header)
            if magic != RECORD_MAGIC or length > _MAX_PAYLOAD_BYTES:
                damage(offset, "no record header")
                return
            if offset + RECORD_HEADER.size + length > size:
                damage(offset, "truncated record")
                return
            payload = file.read(length)
            if zlib.crc32(payload, zlib.crc32(header[:CRC_COVERED])) != crc:
                damage(offset, "checksum mismatch")
                return
            end = offset + RECORD_HEADER.size + length
            yield Frame(Position(index, offset), Position(index, end), kind, payload)
            offset = end


def write_all(fd: int, data: bytes) -> None:
    """Write all of ``data`` to ``fd`` (``os.write`` may write less than asked)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def fsync_dir(directory: Path) -> None:
    """fsync a folder, so that files created, renamed or deleted in it stay so after a crash."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
