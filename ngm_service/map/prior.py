"""Explicit TSDF prior of every field: a grid in the field's own frame, stored where observed.

Each slot spans the field's cube ``[-r, r]^3`` with ``n^3`` grid points (``n = ceil(2 r /
voxel) + 1``): the truncated SDF ``s = SDF / tau`` in [-1, 1] as int16 (``UNOBSERVED`` where
never observed), its observation count (uint8, 0 = never observed), and optionally a colour
with its own count (colour is fused near the surface only). Only observed bricks of 4^3 points
are stored, and of those in free space only the counts (``map.prior_bricks``). Fusion
(``map.prior_fusion``) writes them; evaluation interpolates trilinearly over the corners that
were observed, and reports the *coverage* (the interpolation weight of those corners, in
[0, 1]): blending weighs each field by it, so a field that has not seen a point does not vote
there.

Why a grid per field: fields overlap (a point lies in ~3 balls) and move rigidly with their
anchors, so a per-field grid moves with the field at no cost; ~0.3 MB a field at the defaults
(a dense one was 1.8 MB).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.errors import IncompatibleState
from ngm_service.core.transfer import on
from ngm_service.map import cpu_kernels
from ngm_service.map.config import PriorConfig
from ngm_service.map.prior_bricks import (
    BRICK,
    BRICK_CELLS,
    UNOBSERVED,
    BrickPools,
    DenseGrids,
)
from ngm_service.map.prior_bricks import TSDF_SCALE as _FREE

TSDF_SCALE = float(_FREE)
"""int16 units per unit of s (s = SDF / tau in [-1, 1])."""
NO_DATA_S = 1.0
"""Prior s where no corner was observed (free space, as outside every field)."""
NO_DATA_RGB = 0.5
"""Prior colour where no corner has colour."""
FUSION_BLOCK = 8
"""Grid points per edge of the blocks fusion reports changes of, for the mesh cache
(``prior_fusion.changed_world_boxes``; two bricks of ``map.prior_bricks`` per edge)."""
KERNEL_ON = frozenset({"cpu"})
"""Device types whose reads without autograd go to the numba kernel once it is compiled
(``cpu_kernels.prior_sample``); the host-sync tests count the torch path of the others."""


def grid_points(radius_m: float, voxel_size_m: float) -> int:
    """Grid points per axis so that the spacing is at most ``voxel_size_m``."""
    return math.ceil(2.0 * radius_m / voxel_size_m - 1e-9) + 1


class FieldPrior:
    """Per-slot TSDF grids of a field bank (grown, cleared and saved with it), stored as
    bricks where observed (``map.prior_bricks``).

    Args:
        cfg: Prior settings.
        radius_m: Field radius r (the grid spans ``[-r, r]^3`` in the field frame).
        device: Device of the grids.

    Attributes:
        n: Grid points per axis; spacing_m: their spacing.
        bricks: The brick tables and pools: the tsdf (int16), weight (uint8), colour (uint8
            ``[3]``) and colour weight (uint8) of every observed grid point; read them densely
            with :meth:`dense`, write them with :meth:`store_dense`.
        contributors: slot -> {keyframe id -> float64 ``T_F_C`` of that keyframe's camera in
            the field frame when it was fused}: a graph update that changes ``T_F_C`` makes the
            fused data stale (``map.prior_upkeep``).
    """

    def __init__(self, cfg: PriorConfig, radius_m: float, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.radius_m = float(radius_m)
        self.device = torch.device(device)
        self.n = grid_points(self.radius_m, cfg.voxel_size_m)
        self.spacing_m = 2.0 * self.radius_m / (self.n - 1)
        self.color = bool(cfg.color)
        self.capacity = 0
        self.bricks = BrickPools(self.n, self.color, self.device)
        self.contributors: dict[int, dict[int, np.ndarray]] = {}
        d = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        self._corner = d.to(self.device)  # [8, 3]

    # ------------------------------------------------------------------ slots
    def grow(self, capacity: int) -> None:
        """Reallocate to ``capacity`` slots (new slots unobserved)."""
        if capacity > self.capacity:
            self.bricks.grow(capacity)
            self.capacity = capacity

    def clear(self, ids: Tensor) -> None:
        """Forget everything fused into slots ``ids`` (a new field there)."""
        self.bricks.release(ids)
        for i in ids.tolist():
            self.contributors.pop(int(i), None)

    def dense(self, slots: Tensor) -> DenseGrids:
        """Dense copies of the grids of ``slots``: tsdf int16 ``[m, n^3]`` (``UNOBSERVED``
        where never observed), weight uint8 ``[m, n^3]``, rgb uint8 ``[m, n^3, 3]`` and colour
        weight uint8 ``[m, n^3]`` (empty without colour), x-major."""
        return self.bricks.dense(torch.as_tensor(slots).reshape(-1))

    def store_dense(
        self,
        slots: Tensor,
        tsdf: Tensor,
        weight: Tensor,
        rgb: Tensor | None = None,
        color_weight: Tensor | None = None,
    ) -> None:
        """Replace the grids of ``slots`` by dense ones (shapes as :meth:`dense` gives;
        broadcast from scalars; no colour where ``rgb`` is None); points of weight 0 become
        unobserved."""
        slots = torch.as_tensor(slots).reshape(-1)
        m, v = slots.numel(), self.n**3
        c = v if self.color else 0

        def full(t: Tensor | int | None, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
            out = torch.zeros(shape, dtype=dtype, device=self.device)
            if t is not None:
                out[...] = torch.as_tensor(t).to(self.device, dtype)
            return out

        self.bricks.store_dense(
            slots,
            DenseGrids(
                full(tsdf, (m, v), torch.int16),
                full(weight, (m, v), torch.uint8),
                full(rgb if c else None, (m, c, 3), torch.uint8),
                full(color_weight if c else None, (m, c), torch.uint8),
            ),
        )

    def note_contributor(self, slot: int, keyframe_id: int, T_F_C: np.ndarray) -> None:
        """Record that keyframe ``keyframe_id``, at ``T_F_C`` from the field, was fused into
        ``slot``."""
        self.contributors.setdefault(int(slot), {})[int(keyframe_id)] = np.asarray(
            T_F_C, np.float64
        ).copy()

    def forget_keyframe(self, keyframe_id: int) -> list[int]:
        """Drop a removed keyframe from every slot's contributors; returns those slots (their
        grids still hold its data until they are fused again)."""
        hit = [s for s, kfs in self.contributors.items() if int(keyframe_id) in kfs]
        for s in hit:
            del self.contributors[s][int(keyframe_id)]
        return hit

    # ------------------------------------------------------------- evaluation
    def sample(
        self, field: Tensor, u: Tensor, with_color: bool = True, valid: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Prior at points given in each field's unit cube (``u = p_F / (2 r) + 1/2``).

        The grids are constants of a step or a query: without a gradient in ``u``, on CPU,
        the numba kernel reads them in one pass (``cpu_kernels.prior_sample``; the trilinear
        weights once for SDF and colour, no temporaries); otherwise torch ops do
        (:meth:`sample_torch`, differentiable in ``u``).

        Args:
            field: int64 ``[P]`` slot of each point.
            u: ``[P, 3]`` unit-cube coordinates (differentiable).
            with_color: False leaves the colour at ``NO_DATA_RGB`` (callers that read only
                the coverage or the SDF).
            valid: bool ``[P]``, the pairs to read; the others have no data (coverage 0).

        Returns:
            ``s [P]`` (``NO_DATA_S`` where uncovered), ``rgb [P, 3]`` in [0, 1]
            (``NO_DATA_RGB`` where no colour) and ``coverage [P]`` in [0, 1].
        """
        if self.device.type in KERNEL_ON and not u.requires_grad and u.dtype == torch.float32:
            done = cpu_kernels.prior_sample(self, field, u, with_color, valid)
            if done is not None:
                return done
        s, rgb, cov = self.sample_torch(field, u, with_color)
        if valid is None:
            return s, rgb, cov
        v = on(valid, s.device)
        return (
            torch.where(v, s, NO_DATA_S),
            torch.where(v[:, None], rgb, NO_DATA_RGB),
            torch.where(v, cov, 0.0),
        )

    def sample_torch(
        self, field: Tensor, u: Tensor, with_color: bool = True
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`sample` as torch ops (any device; differentiable in ``u``)."""
        n, nb, C = self.n, self.bricks.nb, BRICK_CELLS
        g = u * float(n - 1)
        inside = ((g >= 0) & (g <= n - 1)).all(dim=-1)
        i0 = g.detach().floor().clamp(0, n - 2).long()
        frac = g - i0.to(g.dtype)  # [P, 3]
        x = i0[:, None, :] + self._corner[None]  # [P, 8, 3] corner grid points
        brick = ((x[..., 0] // BRICK) * nb + x[..., 1] // BRICK) * nb + x[..., 2] // BRICK
        local = ((x[..., 0] % BRICK) * BRICK + x[..., 1] % BRICK) * BRICK + x[..., 2] % BRICK
        e = self.bricks.table[field.long()[:, None], brick].long()  # [P, 8]
        surf, free = e >= 0, e <= -2
        row = e.clamp_min(0) * C + local
        pool = self.bricks.surface.arrays
        t = _flat(pool["tsdf"])[torch.where(surf, row, 0)]
        fw = _flat(self.bricks.free.arrays["weight"])[
            torch.where(free, (-2 - e).clamp_min(0) * C + local, 0)
        ]
        t = torch.where(surf, t, torch.where(free & (fw > 0), _FREE, UNOBSERVED))
        c = self._corner.to(g.dtype)
        tri = (c * frac[:, None, :] + (1 - c) * (1 - frac[:, None, :])).prod(dim=-1)  # [P, 8]
        seen = (t != UNOBSERVED) & inside[:, None]
        a = tri * seen.to(tri.dtype)
        coverage = a.sum(dim=1)
        s = (a * (t.to(g.dtype) * (1.0 / TSDF_SCALE))).sum(dim=1) / coverage.clamp_min(1e-12)
        s = torch.where(coverage > 0, s, torch.full_like(s, NO_DATA_S))
        if not (self.color and with_color):
            rgb = torch.full((field.shape[0], 3), NO_DATA_RGB, dtype=g.dtype, device=g.device)
            return s, rgb, coverage
        at = torch.where(surf, row, 0)
        colored = surf & (_flat(pool["color_weight"])[at] > 0) & inside[:, None]
        ac = tri * colored.to(tri.dtype)
        cc = ac.sum(dim=1)
        col = _flat(pool["rgb"], 3).view(-1, 3)[at].to(g.dtype) * (1.0 / 255.0)  # [P, 8, 3]
        rgb = (ac[..., None] * col).sum(dim=1) / cc.clamp_min(1e-12)[:, None]
        rgb = torch.where(cc[:, None] > 0, rgb, torch.full_like(rgb, NO_DATA_RGB))
        return s, rgb, coverage

    def kernel_arrays(self, with_color: bool = True) -> tuple:
        """The grids as the numba kernels take them (``BrickPools.kernel_arrays``)."""
        return self.bricks.kernel_arrays(with_color)

    # ------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Brick tables and pools (on CPU) and contributors."""
        return {
            "n": self.n,
            "color": self.color,
            "capacity": self.capacity,
            "bricks": self.bricks.state_dict(),
            "contributors": {
                int(s): {
                    "ids": torch.tensor(sorted(k), dtype=torch.long),
                    "T_F_C": torch.from_numpy(np.stack([k[i] for i in sorted(k)]))
                    if k
                    else torch.zeros(0, 4, 4, dtype=torch.float64),
                }
                for s, k in self.contributors.items()
            },
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (same grid size and colour setting; a state of
        dense grids, as written before the bricks, is converted).

        Raises:
            IncompatibleState: The stored grids have another size or colour setting.
        """
        if int(d["n"]) != self.n or bool(d["color"]) != self.color:
            raise IncompatibleState(
                f"stored map has prior grids of {int(d['n'])} points per axis (colour "
                f"{bool(d['color'])}), the settings give {self.n} (colour {self.color}); "
                "map.prior.voxel_size_m and map.prior.color must match the settings it was "
                "written with (or use another data dir)"
            )
        self.bricks = BrickPools(self.n, self.color, self.device)
        if "bricks" in d:
            self.capacity = int(d["capacity"])
            self.bricks.load_state_dict(d["bricks"])
        else:
            self.capacity = int(d["tsdf"].shape[0])
            self.bricks.grow(self.capacity)
            for lo in range(0, self.capacity, 16):  # dense slots a few at a time
                ids = torch.arange(lo, min(lo + 16, self.capacity))
                parts = [d[k][ids] for k in ("tsdf", "weight", "rgb", "color_weight")]
                self.store_dense(ids, *parts)
        self.contributors = {
            int(s): {
                int(k): T.numpy().copy() for k, T in zip(v["ids"].tolist(), v["T_F_C"], strict=True)
            }
            for s, v in d["contributors"].items()
        }

    def memory_bytes(self) -> int:
        """Allocated bytes of the brick tables and pools."""
        return self.bricks.memory_bytes()


def _flat(t: Tensor, width: int = 1) -> Tensor:
    """``t`` flat, or ``width`` zeros (one row) where it is empty: an index into it is then
    masked out, but must exist."""
    return t.reshape(-1) if t.numel() else torch.zeros(width, dtype=t.dtype, device=t.device)
