"""Whether a data dir can hold the service's state, checked before anything starts.

``serve --data-dir D`` writes the write-ahead log, checkpoints and spilled keyframes under D.
A D that is a file, cannot be created or cannot be written would fail deep inside start-up
with a traceback; ``ngm-service serve`` instead exits with code 2 and this reason.

They hold camera images, so only the service's user may read them: folders the service
creates are 0700 (`private_dir`; ``wal/``, ``checkpoints/`` and ``spill/`` are tightened to
0700 when found wider), files 0600 (`PRIVATE_FILE_MODE`). A data dir that exists already is
not changed (it may be shared on purpose); one that others may enter is warned about.
"""

from __future__ import annotations

import logging
import os
import stat
import tempfile
from pathlib import Path
from typing import BinaryIO

from ngm_service.core.errors import NgmServiceError

logger = logging.getLogger(__name__)

PRIVATE_DIR_MODE = 0o700
"""Mode of the folders the service creates under (and for) its data dir."""
PRIVATE_FILE_MODE = 0o600
"""Mode of every file the service writes there."""


class DataDirError(NgmServiceError):
    """The data dir cannot be used (the message names the path and the reason)."""


def check_data_dir(path: str | os.PathLike[str]) -> Path:
    """Create ``path`` if missing (0700) and prove it writable (a probe file is written and
    removed); warn when it exists and other users may enter it.

    Returns:
        The directory.

    Raises:
        DataDirError: It is not a directory, cannot be created, or cannot be written.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise DataDirError(f"data dir {folder}: exists and is not a directory")
    existed = folder.is_dir()
    try:
        _make_private(folder)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".ngm-probe-"):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise DataDirError(f"data dir {folder}: cannot be used ({reason})") from None
    mode = stat.S_IMODE(folder.stat().st_mode)
    if existed and mode & 0o077:
        logger.warning(
            "data dir %s has mode %04o: other users may list it; run: chmod 700 %s",
            folder,
            mode,
            folder,
        )
    return folder


def private_dir(path: str | os.PathLike[str]) -> Path:
    """A folder of the service's own: created 0700 with its missing parents, or tightened to
    0700 when it exists with a wider mode (a folder of another user is left as it is).

    Returns:
        The folder.

    Raises:
        OSError: It cannot be created.
    """
    folder = Path(path)
    _make_private(folder)
    try:
        info = folder.stat()
        if stat.S_IMODE(info.st_mode) != PRIVATE_DIR_MODE and info.st_uid == os.geteuid():
            folder.chmod(PRIVATE_DIR_MODE)
    except OSError as exc:  # e.g. a read-only bind mount: the data still works
        logger.warning("cannot make %s private (chmod 700): %s", folder, exc)
    return folder


def _make_private(folder: Path) -> None:
    """``mkdir -p -m 700``: every folder created (parents too) is 0700."""
    missing = []
    for candidate in (folder, *folder.parents):
        if candidate.exists():
            break
        missing.append(candidate)
    for candidate in reversed(missing):  # exist_ok: made meanwhile by another thread
        candidate.mkdir(mode=PRIVATE_DIR_MODE, exist_ok=True)
    if not folder.is_dir():
        folder.mkdir(mode=PRIVATE_DIR_MODE, exist_ok=True)  # raises the real reason


def open_private(path: str | os.PathLike[str], mode: str = "wb") -> BinaryIO:
    """``open(path, mode)`` of a binary file to write (``"wb"`` or ``"w+b"``), created 0600; an
    existing one is truncated and set to 0600 (``open`` would keep its mode).

    Raises:
        ValueError: ``mode`` is not a binary write mode.
        OSError: It cannot be opened.
    """
    if mode not in ("wb", "w+b", "wb+"):
        raise ValueError(f"open_private: mode {mode!r} is not 'wb' or 'w+b'")
    access = os.O_RDWR if "+" in mode else os.O_WRONLY
    fd = os.open(path, access | os.O_CREAT | os.O_TRUNC, PRIVATE_FILE_MODE)
    try:
        os.fchmod(fd, PRIVATE_FILE_MODE)
        return os.fdopen(fd, mode)
    except BaseException:
        os.close(fd)
        raise
