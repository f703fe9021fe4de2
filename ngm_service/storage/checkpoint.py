"""Atomic, checksummed, versioned checkpoints of the map's state (format: docs/storage.md).

A checkpoint file is ``NGM-CKPT v1\\n``, a u32 length, JSON metadata (with the SHA-256 of the
payload), then the payload: ``torch.save`` of the state dict. It is written to a temp file in
the same folder, fsynced, renamed over its final name and the folder fsynced, so a crash
leaves either the old set of checkpoints or the new one, never a half-written file under a
checkpoint's name. torch is imported inside the functions that need it, so this package stays
importable without torch (the settings import it).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import shutil
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any

from ngm_service.core.errors import NgmServiceError
from ngm_service.storage.data_dir import open_private, private_dir
from ngm_service.storage.wal import Position, fsync_dir

_log = logging.getLogger(__name__)

CHECKPOINT_MAGIC = b"NGM-CKPT v1\n"
FORMAT_VERSION = 1
_U32 = struct.Struct("<I")
_MAX_META_BYTES = 1 << 20
_NAME = re.compile(r"^ckpt-(\d{6,})\.ngmc$")
_TEMP_GLOB = ".ckpt-*.tmp"


class CheckpointError(NgmServiceError):
    """A checkpoint file is not a valid, complete checkpoint."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint's header says about it.

    Attributes:
        path: The file.
        sequence: Number of the checkpoint in this folder (increasing).
        schema_version: Version of the state dict's layout, chosen by its producer.
        config_hash: `config_hash` of the settings the map was built with.
        wal_position: Log position it covers up to (records before it are in the state).
        created_unix_s: Wall-clock time of writing.
        payload_bytes: Length of the torch.save payload.
        payload_sha256: Hex SHA-256 of the payload.
    """

    path: Path
    sequence: int
    schema_version: int
    config_hash: str
    wal_position: Position | None
    created_unix_s: float
    payload_bytes: int
    payload_sha256: str


def config_hash(settings: Mapping[str, Any]) -> str:
    """Stable SHA-256 (hex) of settings as canonical JSON (sorted keys, no whitespace).

    Paths become POSIX strings; anything else not JSON-native raises TypeError (pass
    ``model.model_dump(mode="json")`` for pydantic settings).
    """
    text = json.dumps(
        settings, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_json_default
    )
    return hashlib.sha256(text.encode()).hexdigest()


def save_checkpoint(
    directory: Path | str,
    state: Mapping[str, Any],
    *,
    wal_position: Position | None,
    config_hash: str,
    schema_version: int,
    keep: int = 3,
) -> Path:
    """Write ``state`` atomically as the newest checkpoint; keep the newest ``keep`` files.

    Args:
        directory: Checkpoint folder; created if missing.
        state: Tensors, containers and primitives (what ``torch.load(weights_only=True)``
            accepts).
        wal_position: `WriteAheadLog.position()` taken with no append since ``state`` was
            captured.
        config_hash: `config_hash` of the settings that shaped the state.
        schema_version: Layout version of ``state``.
        keep: Checkpoints to keep (older ones are deleted after the new one is in place).

    Returns:
        The checkpoint's path.

    Raises:
        OSError: Writing failed (e.g. disk full); the partial file is removed and the older
            checkpoints are untouched.
    """
    import torch

    folder = private_dir(directory)  # 0700, files 0600: a checkpoint holds camera images
    for stale in folder.glob(_TEMP_GLOB):  # left by a crash mid-save; never a checkpoint
        stale.unlink()
    sequence = max(_sequences(folder), default=0) + 1
    final, temp = folder / f"ckpt-{sequence:06d}.ngmc", folder / f".ckpt-{sequence:06d}.tmp"
    spool = folder / f".ckpt-{sequence:06d}.payload.tmp"
    try:
        # streamed through a file, not a buffer: a map of many keyframes would otherwise
        # need its payload twice in RAM while saving
        with open_private(spool, "w+b") as raw:
            hashed = _HashingWriter(raw)
            torch.save(dict(state), hashed)
            meta = {
                "format_version": FORMAT_VERSION,
                "sequence": sequence,
                "schema_version": int(schema_version),
                "config_hash": config_hash,
                "wal_position": wal_position.to_json() if wal_position is not None else None,
                "created_unix_s": time.time(),
                "payload_bytes": hashed.size,
                "payload_sha256": hashed.sha256.hexdigest(),
            }
            head = json.dumps(meta, sort_keys=True).encode()
            raw.seek(0)
            with open_private(temp) as file:
                file.write(CHECKPOINT_MAGIC + _U32.pack(len(head)) + head)
                shutil.copyfileobj(raw, file, 8 << 20)
                file.flush()
                os.fsync(file.fileno())
        os.replace(temp, final)
    except OSError:
        temp.unlink(missing_ok=True)  # a full disk gets its space back; older files stay
        raise
    finally:
        spool.unlink(missing_ok=True)
    fsync_dir(folder)
    _prune(folder, keep)
    return final


class _HashingWriter(io.RawIOBase):
    """A write-only file that forwards to ``raw`` and keeps the SHA-256 and size."""

    def __init__(self, raw: Any) -> None:
        self.raw = raw
        self.sha256 = hashlib.sha256()
        self.size = 0

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        self.sha256.update(view)
        self.size += len(view)
        self.raw.write(view)
        return len(view)


def load_latest_checkpoint(
    directory: Path | str, *, map_location: str = "cpu", warnings: list[str] | None = None
) -> tuple[dict[str, Any], CheckpointMeta] | None:
    """The newest checkpoint that verifies and loads, or None; never raises for bad files.

    Invalid, truncated or partial files are skipped with a logged warning (also appended to
    ``warnings`` when given) and the next older one is tried.
    """
    for path in reversed(_checkpoint_paths(Path(directory))):
        try:
            return read_checkpoint(path, map_location=map_location)
        except CheckpointError as exc:
            message = f"skipped checkpoint {path.name}: {exc}"
            _log.warning(message)
            if warnings is not None:
                warnings.append(message)
    return None


def read_checkpoint(
    path: Path | str, *, map_location: str = "cpu"
) -> tuple[dict[str, Any], CheckpointMeta]:
    """Verify and load one checkpoint file.

    Raises:
        CheckpointError: Not a complete, valid checkpoint of a format this version reads.
    """
    import torch

    meta, payload = _read_verified(Path(path))
    try:
        state = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a bad pickle; all mean invalid
        raise CheckpointError(f"payload does not load: {exc}") from exc
    return state, meta


def list_checkpoints(directory: Path | str) -> list[CheckpointMeta]:
    """Metadata of the checkpoints that verify (checksum, not unpickling), oldest first."""
    metas = []
    for path in _checkpoint_paths(Path(directory)):
        try:
            metas.append(_read_verified(path)[0])
        except CheckpointError:
            continue
    return metas


def oldest_retained_position(directory: Path | str) -> Position | None:
    """Smallest log position of the checkpoints whose header reads: the log before it is not
    needed by any of them (the most `WriteAheadLog.compact` may remove); None if none has one.

    Only the headers are read (this runs after every save, and a map's checkpoints can be
    gigabytes); one whose payload is damaged still counts, which can only keep more log."""
    positions = []
    for path in _checkpoint_paths(Path(directory)):
        try:
            with path.open("rb") as file:
                meta, _ = _parse_head(path, file.read(_HEAD_MAX))
        except (OSError, CheckpointError):
            continue
        if meta.wal_position is not None:
            positions.append(meta.wal_position)
    return min(positions, default=None)


_HEAD_MAX = len(CHECKPOINT_MAGIC) + _U32.size + _MAX_META_BYTES
"""Most bytes before a checkpoint's payload."""


def _parse_head(path: Path, data: bytes) -> tuple[CheckpointMeta, int]:
    """The metadata at the start of ``data`` (a checkpoint file, or its first bytes) and
    where the payload starts.

    Raises:
        CheckpointError: Not a v1 checkpoint, or a truncated or bad header.
    """
    if not data.startswith(CHECKPOINT_MAGIC):
        raise CheckpointError("not an NGM-CKPT v1 file")
    start = len(CHECKPOINT_MAGIC) + _U32.size
    if len(data) < start or _U32.unpack_from(data, len(CHECKPOINT_MAGIC))[0] > _MAX_META_BYTES:
        raise CheckpointError("truncated or garbled header")
    head_end = start + _U32.unpack_from(data, len(CHECKPOINT_MAGIC))[0]
    try:
        raw = json.loads(data[start:head_end])
        return _meta_from_json(path, raw), head_end
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"bad metadata: {exc}") from exc


def _read_verified(path: Path) -> tuple[CheckpointMeta, memoryview]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"unreadable: {exc}") from exc
    meta, head_end = _parse_head(path, data)
    payload = memoryview(data)[head_end:]  # no copy of a possibly large payload
    if len(payload) != meta.payload_bytes:
        raise CheckpointError(f"payload is {len(payload)} bytes, header says {meta.payload_bytes}")
    if hashlib.sha256(payload).hexdigest() != meta.payload_sha256:
        raise CheckpointError("payload checksum mismatch")
    return meta, payload


def _meta_from_json(path: Path, raw: dict[str, Any]) -> CheckpointMeta:
    if raw["format_version"] > FORMAT_VERSION:
        raise ValueError(f"format v{raw['format_version']} is newer than this reader")
    position = raw["wal_position"]
    return CheckpointMeta(
        path=path,
        sequence=int(raw["sequence"]),
        schema_version=int(raw["schema_version"]),
        config_hash=str(raw["config_hash"]),
        wal_position=Position.from_json(position) if position is not None else None,
        created_unix_s=float(raw["created_unix_s"]),
        payload_bytes=int(raw["payload_bytes"]),
        payload_sha256=str(raw["payload_sha256"]),
    )


def _checkpoint_paths(folder: Path) -> list[Path]:
    """Checkpoint files by sequence, oldest first (temp files never match)."""
    if not folder.is_dir():
        return []
    return [folder / f"ckpt-{s:06d}.ngmc" for s in sorted(_sequences(folder))]


def _sequences(folder: Path) -> list[int]:
    return [int(m.group(1)) for p in folder.iterdir() if (m := _NAME.match(p.name))]


def _prune(folder: Path, keep: int) -> None:
    paths = _checkpoint_paths(folder)
    for path in paths[: max(len(paths) - max(keep, 1), 0)]:
        path.unlink()
    fsync_dir(folder)


def _json_default(value: object) -> object:
    if isinstance(value, PurePath):
        return value.as_posix()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable settings")
