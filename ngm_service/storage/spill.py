"""Keyframe images spilled out of RAM: a pair of ``.npy`` files per keyframe, read back whole
(into the store's read-back cache) or pixel by pixel through memory maps.

The files are a cache, not a record (the write-ahead log and checkpoints hold the images), so
every store writes into a fresh folder of its own, ``<root>/store-XXXXXXXX/``, and removes it
when closed, garbage-collected or at interpreter exit. A live folder holds an ``flock`` on its
``lock`` file; folders whose lock is free belong to a process that died without cleaning up
(SIGKILL) and are removed by the next store under the same root. Without a root the folder is
a private temporary directory (``tempfile.mkdtemp``).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
import time
import weakref
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ngm_service.core.errors import Overloaded
from ngm_service.storage.data_dir import open_private, private_dir

_PREFIX = "store-"
_LOCK = "lock"
_YOUNG_S = 10.0  # an unlocked folder this new may be one that another store is creating


class SpillFolder:
    """Images of spilled keyframes, by keyframe id.

    Args:
        root: Folder to create the store's own folder in (e.g. ``<data-dir>/spill``); None
            uses a private temporary directory.
        max_open: Memory maps kept open for pixel reads (each holds a file descriptor).
    """

    def __init__(self, root: Path | str | None = None, max_open: int = 32) -> None:
        if root is not None:
            root = private_dir(root)  # 0700 (mkdtemp's folder is 0700 too), files 0600
            sweep_stale(root)
        self.path = Path(tempfile.mkdtemp(prefix=_PREFIX if root else "ngm-spill-", dir=root))
        lock_fd = os.open(self.path / _LOCK, os.O_CREAT | os.O_RDWR, 0o600)
        fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._max_open = max(1, int(max_open))
        self._maps: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._bytes: dict[int, int] = {}
        self._total_bytes = 0  # kept, not summed: status reads it from another thread
        self._finalizer = weakref.finalize(self, _remove, self.path, lock_fd)

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self._bytes

    def __len__(self) -> int:
        return len(self._bytes)

    @property
    def bytes_on_disk(self) -> int:
        """Bytes of every spill file (headers included)."""
        return self._total_bytes

    def write(self, keyframe_id: int, rgb: np.ndarray, depth_q: np.ndarray) -> None:
        """Store a keyframe's uint8 ``[H, W, 3]`` colour and int16 ``[H, W]`` depth.

        Raises:
            Overloaded: The files cannot be written (disk full, folder gone): retry later.
        """
        kid = int(keyframe_id)
        self._forget_maps(kid)
        try:
            for kind, image in (("rgb", rgb), ("depth", depth_q)):
                with open_private(self._file(kid, kind)) as file:
                    np.save(file, np.ascontiguousarray(image), allow_pickle=False)
        except OSError as exc:
            raise Overloaded(f"cannot spill keyframe {kid} to {self.path}: {exc}") from None
        size = sum(self._file(kid, k).stat().st_size for k in ("rgb", "depth"))
        self._total_bytes += size - self._bytes.get(kid, 0)
        self._bytes[kid] = size

    def read(self, keyframe_id: int) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb, depth_q)`` of a spilled keyframe, read whole."""
        kid = int(keyframe_id)
        return tuple(np.load(self._file(kid, k), allow_pickle=False) for k in ("rgb", "depth"))

    def pixels(self, keyframe_id: int, kind: str, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Values of image ``kind`` (``"rgb"`` or ``"depth"``) at integer pixels ``(v, u)``.

        Only the pages that hold the pixels are read (memory map).
        """
        key = (int(keyframe_id), kind)
        image = self._maps.pop(key, None)
        if image is None:
            image = np.load(self._file(*key), mmap_mode="r", allow_pickle=False)
            while len(self._maps) >= self._max_open:
                self._maps.popitem(last=False)
        self._maps[key] = image
        return np.asarray(image[v, u])

    def delete(self, keyframe_id: int) -> None:
        """Remove a keyframe's files (no error if it has none)."""
        kid = int(keyframe_id)
        self._forget_maps(kid)
        size = self._bytes.pop(kid, None)
        if size is not None:
            self._total_bytes -= size
            for kind in ("rgb", "depth"):
                self._file(kid, kind).unlink(missing_ok=True)

    def clear(self) -> None:
        """Remove every keyframe's files (the folder stays)."""
        for kid in list(self._bytes):
            self.delete(kid)

    def close(self) -> None:
        """Remove the folder and release its lock (idempotent)."""
        self._maps.clear()
        self._bytes.clear()
        self._total_bytes = 0
        self._finalizer()

    def _file(self, keyframe_id: int, kind: str) -> Path:
        return self.path / f"kf-{keyframe_id}.{kind}.npy"

    def _forget_maps(self, keyframe_id: int) -> None:
        for kind in ("rgb", "depth"):
            self._maps.pop((keyframe_id, kind), None)


def sweep_stale(root: Path) -> list[Path]:
    """Remove the store folders under ``root`` that no live process holds; returns them."""
    removed = []
    for folder in root.glob(f"{_PREFIX}*"):
        try:
            fd = os.open(folder / _LOCK, os.O_RDWR)
        except FileNotFoundError:  # no lock file: being created now, or a crash right then
            try:
                if time.time() - folder.stat().st_mtime < _YOUNG_S:
                    continue
            except OSError:
                continue  # gone meanwhile
            fd = None
        except OSError:
            continue
        try:
            if fd is not None:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            continue  # a live store
        finally:
            if fd is not None:
                os.close(fd)
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def _remove(path: Path, lock_fd: int) -> None:
    shutil.rmtree(path, ignore_errors=True)
    os.close(lock_fd)
