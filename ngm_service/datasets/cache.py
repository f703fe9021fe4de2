"""On-disk cache of re-rendered frames, outside the repository.

Location: ``$NGM_CACHE_DIR/renders/<key>/`` when ``NGM_CACHE_DIR`` is set, else
``${XDG_CACHE_HOME:-~/.cache}/ngm/renders/<key>/``. The key hashes everything the pixels depend
on (mesh file bytes, poses, intrinsics, renderer version, options), so stale entries are never
reused; delete the folder to reclaim space. One compressed ``frame%06d.npz`` per frame holds
``rgb`` (uint8) and ``depth_m`` (float32, exact). Writes are atomic (temp file + rename), so
concurrent readers never see partial files.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np


def user_cache_dir() -> Path:
    """``$NGM_CACHE_DIR``, else ``${XDG_CACHE_HOME:-~/.cache}/ngm`` (not created)."""
    env = os.environ.get("NGM_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "ngm"


def cache_root() -> Path:
    """The folder that holds every render cache entry (not created)."""
    return user_cache_dir() / "renders"


def cache_key(*parts: bytes | str | np.ndarray) -> str:
    """A short stable hex digest of byte strings, strings and arrays (dtype/shape included)."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        elif isinstance(p, str):
            h.update(p.encode())
        else:
            h.update(bytes(p))
        h.update(b"\x00")
    return h.hexdigest()[:24]


class RenderCache:
    """Per-frame store of ``(rgb, depth_m)`` under ``cache_root() / key``.

    Args:
        key: Entry name, usually from :func:`cache_key`.
        root: Override of :func:`cache_root` (tests).
    """

    def __init__(self, key: str, root: Path | None = None) -> None:
        self.dir = (root if root is not None else cache_root()) / key

    def _path(self, i: int) -> Path:
        return self.dir / f"frame{i:06d}.npz"

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The cached frame ``i`` or None (a corrupt file counts as missing)."""
        p = self._path(i)
        if not p.exists():
            return None
        try:
            with np.load(p) as z:
                return z["rgb"], z["depth_m"]
        except (OSError, ValueError, KeyError):
            return None

    def put(self, i: int, rgb: np.ndarray, depth_m: np.ndarray) -> None:
        """Store frame ``i`` atomically; failures to write (read-only disk) are ignored."""
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.dir, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, rgb=rgb, depth_m=depth_m)
            os.replace(tmp, self._path(i))
        except OSError:
            return
