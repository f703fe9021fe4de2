"""Spatial index of field centres for k-nearest-field queries.

On the host a scipy cKDTree (or the numba kernel) searches; on a GPU an exhaustive torch search
(``map.device_knn``) keeps the query on the device. The index is rebuilt lazily, only when the
bank's ``version`` changed (fields added, removed or moved); training steps do not move centres
and keep it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ngm_service.map import cpu_kernels, device_knn

_PARALLEL_MIN_POINTS = 16_384


class FieldIndex:
    """k-nearest field centres of query points.

    Args:
        bank: A ``FieldBank`` (anything with ``version``, ``alive_ids()`` and ``centers_W()``).
        field_ids: Optional fixed subset of field ids to index (e.g. trained fields only for a
            mesh); alive fields only. None indexes every alive field.
        workers: Threads of the kd-tree query (-1 = all cores).
        kernels: Search a few hundred fields exhaustively with the numba kernel once compiled
            (``map.cpu_kernels``; faster than the kd-tree there).
        device_search: :meth:`knn_tensor` searches in torch on the bank's device (no host
            round trip); None does so except on a CPU bank, where the kd-tree is faster
            (100k points, 1,000 fields, 2-core CPU: 28 ms against 118 ms).
    """

    def __init__(
        self,
        bank: Any,
        field_ids: Sequence[int] | torch.Tensor | None = None,
        workers: int = -1,
        kernels: bool = True,
        device_search: bool | None = None,
    ) -> None:
        self._bank = bank
        self.kernels = kernels
        self.device_search = device_search
        self._subset = None if field_ids is None else torch.as_tensor(field_ids).long().cpu()
        self._workers = workers
        self._version: int | None = None
        self._tree: Any = None
        self._ids = np.empty(0, np.int64)
        self._ids_or_missing = np.full(1, -1, np.int64)
        self._centers_W = np.empty((0, 3), np.float64)
        self._ids_dev = torch.empty(0, dtype=torch.long)
        self._centers_dev = torch.empty((0, 3))
        self.rebuilds = 0
        """How many times the tree was rebuilt (for tests and stats)."""

    @property
    def field_ids(self) -> np.ndarray:
        """int64 [n] ids of the indexed fields (row order of the tree)."""
        self.refresh()
        return self._ids

    @property
    def centers_W(self) -> np.ndarray:
        """float64 [n, 3] centres of the indexed fields, world frame."""
        self.refresh()
        return self._centers_W

    def __len__(self) -> int:
        return int(self.field_ids.shape[0])

    def refresh(self) -> bool:
        """Rebuild the tree when the bank changed.

        Returns:
            True when the tree was rebuilt.
        """
        version = int(self._bank.version)
        if self._version == version:
            return False
        from scipy.spatial import cKDTree

        ids = self._bank.alive_ids().detach().cpu().long()
        if self._subset is not None:
            ids = ids[torch.isin(ids, self._subset)]
        centers = self._bank.centers_W()[ids.to(self._bank.centers_W().device)]
        self._ids = ids.numpy().astype(np.int64)
        self._ids_or_missing = np.append(self._ids, -1)
        self._centers_W = centers.detach().cpu().double().numpy().reshape(-1, 3)
        self._tree = cKDTree(self._centers_W) if len(self._ids) else None
        self._centers_dev = centers.detach().float().reshape(-1, 3).contiguous()
        self._ids_dev = ids.to(self._centers_dev.device)
        self._version = version
        self.rebuilds += 1
        return True

    def knn(
        self, p_W: np.ndarray | torch.Tensor, k: int, max_distance_m: float = np.inf
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The k nearest indexed fields of every point.

        Args:
            p_W: [N, 3] query points, world frame, metres.
            k: Number of neighbours.
            max_distance_m: Neighbours farther than this are reported missing (speeds up the
                search for far points).

        Returns:
            ids: int64 [N, k] field ids sorted by distance, -1 where missing.
            dist_m: float32 [N, k] distances, +inf where missing.
        """
        self.refresh()
        pts = p_W.detach().cpu().numpy() if isinstance(p_W, torch.Tensor) else np.asarray(p_W)
        pts = pts.reshape(-1, 3)
        n = pts.shape[0]
        if self._tree is None or not n:
            ids = np.full((n, k), -1, np.int64)
            return torch.from_numpy(ids), torch.from_numpy(np.full((n, k), np.inf, np.float32))
        brute = cpu_kernels.knn(pts, self._centers_W, k, max_distance_m) if self.kernels else None
        if brute is not None:
            rows, dist = brute
            return torch.from_numpy(self._ids_or_missing[rows]), torch.from_numpy(dist)
        # scipy splits a query over Python threads started per call: ~1 ms that only
        # pays off for large queries
        workers = self._workers if n >= _PARALLEL_MIN_POINTS else 1
        d, j = self._tree.query(pts, k=k, distance_upper_bound=max_distance_m, workers=workers)
        # scipy reports a missing neighbour as row len(ids) at distance inf
        ids = self._ids_or_missing[np.asarray(j).reshape(n, k)]
        dist = np.asarray(d, np.float32).reshape(n, k)
        return torch.from_numpy(ids), torch.from_numpy(dist)

    def searches_on_device(self) -> bool:
        """Whether :meth:`knn_tensor` runs in torch on the bank's device."""
        if self.device_search is None:
            return torch.device(self._bank.device).type != "cpu"
        return self.device_search

    def knn_tensor(
        self, p_W: torch.Tensor, k: int, max_distance_m: float = np.inf
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`knn` of points on the bank's device, answered on that device.

        With :meth:`searches_on_device` nothing is read back (the index's own tensors are
        rebuilt only when the bank's version changed); otherwise the host search is used.
        """
        self.refresh()
        if self.searches_on_device():
            return device_knn.knn_brute(
                p_W.reshape(-1, 3), self._centers_dev, self._ids_dev, k, max_distance_m
            )
        ids, dist = self.knn(p_W, k, max_distance_m)
        if p_W.device != ids.device:
            ids, dist = ids.to(p_W.device), dist.to(p_W.device)
        return ids, dist

    def first_field(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The first indexed field's id (a 0-d tensor) and centre ``[3]``, on the bank's
        device: what padding pairs evaluate (any valid field at a point inside it)."""
        self.refresh()
        return self._ids_dev[0], self._centers_dev[0]
