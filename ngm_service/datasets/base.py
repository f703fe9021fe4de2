"""The ``Dataset`` protocol every reader implements, and a small base class for them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ngm_service.datasets.types import Frame, Intrinsics


@runtime_checkable
class Dataset(Protocol):
    """A finite, indexable sequence of posed RGB-D frames.

    ``poses_W_C`` must be available without decoding any image (benchmarks and the SLAM
    simulator read it), and frames must be produced lazily by ``__getitem__``.
    """

    name: str

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics shared by every frame."""
        ...

    @property
    def poses_W_C(self) -> np.ndarray:
        """``[N, 4, 4]`` float64 camera-to-world poses (GT or given trajectory)."""
        ...

    @property
    def gt_mesh_path(self) -> Path | None:
        """Path of the ground-truth mesh, or None."""
        ...

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]: ...


class SequenceDataset:
    """Base class: subclasses set ``name``, ``_intrinsics``, ``_poses_W_C``, ``_timestamps_s``
    and implement :meth:`_load(i)` returning ``(rgb, depth_m)`` for sequence position ``i``.
    """

    name: str = "dataset"
    _intrinsics: Intrinsics
    _poses_W_C: np.ndarray
    _timestamps_s: np.ndarray
    _gt_mesh_path: Path | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics shared by every frame."""
        return self._intrinsics

    @property
    def poses_W_C(self) -> np.ndarray:
        """``[N, 4, 4]`` float64 camera-to-world poses (a copy)."""
        return self._poses_W_C.copy()

    @property
    def timestamps_s(self) -> np.ndarray:
        """``[N]`` float64 timestamps in seconds."""
        return self._timestamps_s.copy()

    @property
    def gt_mesh_path(self) -> Path | None:
        """Path of the ground-truth mesh, or None."""
        return self._gt_mesh_path

    def __len__(self) -> int:
        return len(self._poses_W_C)

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        i = int(i) % n
        rgb, depth_m = self._load(i)
        return Frame(
            index=i,
            timestamp_s=float(self._timestamps_s[i]),
            rgb=rgb,
            depth_m=depth_m,
            intrinsics=self._intrinsics,
            T_W_C=self._poses_W_C[i].copy(),
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def __repr__(self) -> str:
        k = self._intrinsics
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames, {k.width}x{k.height})"


def select_indices(n: int, stride: int = 1, max_frames: int | None = None) -> np.ndarray:
    """Indices ``0, stride, 2*stride, ...`` of an ``n``-frame sequence, at most ``max_frames``.

    Args:
        n: Number of frames available.
        stride: Keep every ``stride``-th frame (>= 1).
        max_frames: Keep at most this many (after the stride); None keeps all.

    Returns:
        int64 array of the kept source indices.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    idx = np.arange(0, n, stride, dtype=np.int64)
    if max_frames is not None:
        idx = idx[: max(0, int(max_frames))]
    return idx
