"""Whether a data dir can hold the service's state, checked before anything starts.

``serve --data-dir D`` writes the write-ahead log, checkpoints and spilled keyframes under D.
A D that is a file, cannot be created or cannot be written would fail deep inside start-up
with a traceback; ``ngm-service serve`` instead exits with code 2 and this reason.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ngm_service.core.errors import NgmServiceError


class DataDirError(NgmServiceError):
    """The data dir cannot be used (the message names the path and the reason)."""


def check_data_dir(path: str | os.PathLike[str]) -> Path:
    """Create ``path`` if missing and prove it writable (a probe file is written and removed).

    Returns:
        The directory.

    Raises:
        DataDirError: It is not a directory, cannot be created, or cannot be written.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise DataDirError(f"data dir {folder}: exists and is not a directory")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".ngm-probe-"):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise DataDirError(f"data dir {folder}: cannot be used ({reason})") from None
    return folder
