"""Sparse storage of the prior grids: bricks of 4^3 grid points, allocated only where observed.

A field's cube holds ``n^3`` grid points (64^3 at the defaults), but a depth camera observes a
third of them and a surface runs through a tenth of the bricks: a dense grid was 1.8 MB a
field, two thirds of a field's memory. Here each slot has a table of its ``nb^3`` bricks
(``nb = ceil(n / 4)``), and each entry says where that brick's data is:

- ``NO_BRICK`` (-1): never observed (every point ``UNOBSERVED``);
- ``e >= 0``: a *surface* brick, row ``e`` of the surface pool: tsdf (int16), weight, colour
  and colour weight of its 64 points;
- ``e <= -2``: a *free* brick, row ``-2 - e`` of the free pool, where every observed point
  has ``s = 1`` (free space in front of a surface) and no colour: only the 64 weights are
  kept (a point of weight 0 is unobserved).

The layout is lossless: :meth:`BrickPools.dense` gives back exactly the dense grids that
:meth:`BrickPools.store_dense` was given (tests compare fusion and reads with the dense
reference). Within a brick the points are x-major (``l = (x % 4) 16 + (y % 4) 4 + z % 4``),
and the eight corners of a trilinear read fall into one brick seven times in eight.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.growth import grown

BRICK = 4
"""Grid points per brick edge."""
BRICK_CELLS = BRICK**3
NO_BRICK = -1
"""Table entry of a brick never observed."""
TSDF_SCALE = 32767
"""The tsdf of an observed point of a free brick (s = 1)."""
UNOBSERVED = -32768
"""The tsdf of a grid point never observed (weight 0): a read tests one array, not two
(the weight is for fusion)."""
POOL_STEP = 512
"""Rows a pool grows by at least (a surface row is 448 bytes)."""


class DenseGrids(NamedTuple):
    """Dense grids of some slots, flat x-major ``[m, n^3]`` (rgb ``[m, n^3, 3]``)."""

    tsdf: Tensor
    weight: Tensor
    rgb: Tensor
    color_weight: Tensor


def bricks_per_axis(n: int) -> int:
    """Bricks per axis of a grid of ``n`` points per axis."""
    return -(-n // BRICK)


def brick_order(n: int) -> Tensor:
    """int64 ``[n^3]``: position in the brick layout (``brick * 64 + l``) of each grid point,
    x-major."""
    nb = bricks_per_axis(n)
    i = torch.arange(n)
    x, y, z = torch.meshgrid(i, i, i, indexing="ij")
    b = ((x // BRICK) * nb + y // BRICK) * nb + z // BRICK
    local = ((x % BRICK) * BRICK + y % BRICK) * BRICK + z % BRICK
    return (b * BRICK_CELLS + local).reshape(-1)


class RowPool:
    """Rows of fixed shape handed out and taken back (one pool of bricks).

    Args:
        fields: name -> (row shape, dtype, fill of a fresh row).
        device: Where the rows live.
    """

    def __init__(self, fields: dict[str, tuple[tuple[int, ...], torch.dtype, int]], device):
        self.fields, self.device = fields, device
        self.arrays = {
            k: torch.empty((0, *s), dtype=d, device=device) for k, (s, d, _) in fields.items()
        }
        self.capacity = 0
        self.top = 0  # rows from here on were never handed out
        self.spare: list[int] = []  # rows handed back

    def take(self, k: int) -> Tensor:
        """int64 ``[k]`` rows, set to their fill values."""
        reuse = min(k, len(self.spare))
        rows = self.spare[len(self.spare) - reuse :]
        del self.spare[len(self.spare) - reuse :]
        fresh = k - reuse
        if self.top + fresh > self.capacity:
            self._grow(max(self.top + fresh, self.capacity + max(POOL_STEP, self.capacity // 8)))
        rows += range(self.top, self.top + fresh)
        self.top += fresh
        out = torch.tensor(rows, dtype=torch.long)
        if reuse:  # fresh rows were filled when the pool grew
            back = out[:reuse].to(self.device)
            for name, (_, _, fill) in self.fields.items():
                self.arrays[name][back] = fill
        return out

    def give_back(self, rows: Tensor) -> None:
        """Return ``rows`` to the pool."""
        self.spare.extend(rows.tolist())

    def _grow(self, capacity: int) -> None:
        for name, (_, _, fill) in self.fields.items():
            self.arrays[name] = grown(self.arrays[name], capacity, fill)
        self.capacity = capacity

    def used(self) -> int:
        """Rows handed out and not given back."""
        return self.top - len(self.spare)

    def memory_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.arrays.values())

    def state_dict(self) -> dict:
        return {
            "arrays": {k: v[: self.top].cpu() for k, v in self.arrays.items()},
            "spare": torch.tensor(self.spare, dtype=torch.long),
        }

    def load_state_dict(self, d: dict, device) -> None:
        top = int(next(iter(d["arrays"].values())).shape[0])
        self.arrays = {k: d["arrays"][k].to(device).clone() for k in self.fields}
        self.capacity = self.top = top
        self.spare = [int(r) for r in d["spare"].tolist()]


class BrickPools:
    """Brick tables of every slot and the two pools (see the module docstring).

    Args:
        n: Grid points per axis; color: keep colour; device: where the grids live.
    """

    def __init__(self, n: int, color: bool, device: torch.device):
        self.n, self.color, self.device = n, color, device
        self.nb = bricks_per_axis(n)
        self.per_slot = self.nb**3
        c = BRICK_CELLS if color else 1
        u8 = torch.uint8
        self.surface = RowPool(
            {
                "tsdf": ((BRICK_CELLS,), torch.int16, UNOBSERVED),
                "weight": ((BRICK_CELLS,), u8, 0),
                "rgb": ((c, 3), u8, 0),
                "color_weight": ((c,), u8, 0),
            },
            device,
        )
        self.free = RowPool({"weight": ((BRICK_CELLS,), u8, 0)}, device)
        self.table = torch.full((0, self.per_slot), NO_BRICK, dtype=torch.int32, device=device)
        self._order: Tensor | None = None

    # ------------------------------------------------------------------ slots
    def grow(self, capacity: int) -> None:
        self.table = grown(self.table, capacity, NO_BRICK)

    def release(self, ids: Tensor) -> None:
        """Forget the bricks of slots ``ids``."""
        e = self.table[ids.to(self.device)].reshape(-1).long()
        self.surface.give_back(e[e >= 0].cpu())
        self.free.give_back((-2 - e[e <= -2]).cpu())
        self.table[ids.to(self.device)] = NO_BRICK

    def provide(self, slots: Tensor, bricks: Tensor, need: Tensor, seen: Tensor) -> None:
        """Give bricks a row as fusion found they need: ``need`` 1 a free row for a brick
        never observed, with a count of 1 at the points of the bits of ``seen`` (int64), 2 a
        surface row for one unobserved or free (its weights move over; fusion then writes
        it)."""
        slots, bricks, need = (t.to(self.device).long() for t in (slots, bricks, need))
        e = self.table[slots, bricks].long()
        to_free = (need == 1) & (e == NO_BRICK)
        if to_free.any():
            rows = self.free.take(int(to_free.sum())).to(self.device)
            bit = torch.arange(BRICK_CELLS, device=self.device)
            counts = (seen.to(self.device)[to_free, None] >> bit) & 1
            self.free.arrays["weight"][rows] = counts.to(torch.uint8)
            self.table[slots[to_free], bricks[to_free]] = (-2 - rows).int()
        to_surf = (need == 2) & (e < 0)
        if to_surf.any():
            rows = self.surface.take(int(to_surf.sum())).to(self.device)
            old = e[to_surf]
            was_free = old <= -2
            if was_free.any():
                q = -2 - old[was_free]
                w = self.free.arrays["weight"][q]
                self.surface.arrays["weight"][rows[was_free]] = w
                self.surface.arrays["tsdf"][rows[was_free]] = torch.where(
                    w > 0, TSDF_SCALE, UNOBSERVED
                ).to(torch.int16)
                self.free.give_back(q.cpu())
            self.table[slots[to_surf], bricks[to_surf]] = rows.int()

    # ------------------------------------------------------------- dense view
    def order(self) -> Tensor:
        if self._order is None:
            self._order = brick_order(self.n).to(self.device)
        return self._order

    def dense(self, slots: Tensor) -> DenseGrids:
        """The dense grids of ``slots`` (a copy)."""
        slots = slots.to(self.device).long().reshape(-1)
        m, P, C = slots.numel(), self.per_slot, BRICK_CELLS
        e = self.table[slots].long().reshape(-1)  # [m * P]
        tsdf = torch.full((m * P, C), UNOBSERVED, dtype=torch.int16, device=self.device)
        weight = torch.zeros((m * P, C), dtype=torch.uint8, device=self.device)
        c = C if self.color else 1
        rgb = torch.zeros((m * P, c, 3), dtype=torch.uint8, device=self.device)
        cw = torch.zeros((m * P, c), dtype=torch.uint8, device=self.device)
        s = e >= 0
        pool = self.surface.arrays
        tsdf[s], weight[s] = pool["tsdf"][e[s]], pool["weight"][e[s]]
        if self.color:
            rgb[s], cw[s] = pool["rgb"][e[s]], pool["color_weight"][e[s]]
        f = e <= -2
        w = self.free.arrays["weight"][-2 - e[f]]
        weight[f] = w
        tsdf[f] = torch.where(w > 0, TSDF_SCALE, UNOBSERVED).to(torch.int16)
        order = self.order()

        def flat(t: Tensor) -> Tensor:
            return t.reshape(m, P * t.shape[1], *t.shape[2:])[:, order]

        if not self.color:
            none = torch.zeros((m, 0), dtype=torch.uint8, device=self.device)
            return DenseGrids(flat(tsdf), flat(weight), none[..., None].expand(m, 0, 3), none)
        return DenseGrids(flat(tsdf), flat(weight), flat(rgb), flat(cw))

    def store_dense(self, slots: Tensor, grids: DenseGrids) -> None:
        """Replace the grids of ``slots`` by dense ones (points of weight 0 become
        ``UNOBSERVED`` whatever their tsdf)."""
        slots = slots.to(self.device).long().reshape(-1)
        m, P, C = slots.numel(), self.per_slot, BRICK_CELLS
        order = self.order()

        def bricked(t: Tensor, fill: int) -> Tensor:
            out = torch.full((m, P * C, *t.shape[2:]), fill, dtype=t.dtype, device=self.device)
            out[:, order] = t.to(self.device)
            return out.reshape(m * P, C, *t.shape[2:])

        weight = bricked(grids.weight, 0)
        tsdf = torch.where(weight > 0, bricked(grids.tsdf, UNOBSERVED), UNOBSERVED).to(torch.int16)
        seen = weight > 0
        surf = (seen & (tsdf != TSDF_SCALE)).any(1)
        if self.color:
            rgb, cw = bricked(grids.rgb, 0), bricked(grids.color_weight, 0)
            surf |= (cw > 0).any(1)
        free = seen.any(1) & ~surf
        self.release(slots)
        table = torch.full((m * P,), NO_BRICK, dtype=torch.int32, device=self.device)
        if surf.any():
            rows = self.surface.take(int(surf.sum())).to(self.device)
            pool = self.surface.arrays
            pool["tsdf"][rows], pool["weight"][rows] = tsdf[surf], weight[surf]
            if self.color:
                pool["rgb"][rows], pool["color_weight"][rows] = rgb[surf], cw[surf]
            table[surf] = rows.int()
        if free.any():
            rows = self.free.take(int(free.sum())).to(self.device)
            self.free.arrays["weight"][rows] = weight[free]
            table[free] = (-2 - rows).int()
        self.table[slots] = table.reshape(m, P)

    # ------------------------------------------------------------------ state
    def kernel_arrays(self, with_color: bool = True) -> tuple:
        """The flat zero-copy numpy views the numba kernels read and write (CPU only):
        ``(table, tsdf, weight, rgb, color_weight, free_weight, nb)``; colour arrays of one
        element without colour."""
        s, one = self.surface.arrays, np.zeros(1, np.uint8)
        color = self.color and with_color
        return (
            self.table.numpy().reshape(-1),
            s["tsdf"].numpy().reshape(-1),
            s["weight"].numpy().reshape(-1),
            s["rgb"].numpy().reshape(-1) if color else one,
            s["color_weight"].numpy().reshape(-1) if color else one,
            self.free.arrays["weight"].numpy().reshape(-1),
            int(self.nb),
        )

    def memory_bytes(self) -> int:
        return (
            self.table.numel() * self.table.element_size()
            + self.surface.memory_bytes()
            + self.free.memory_bytes()
        )

    def state_dict(self) -> dict:
        return {
            "brick": BRICK,
            "table": self.table.cpu(),
            "surface": self.surface.state_dict(),
            "free": self.free.state_dict(),
        }

    def load_state_dict(self, d: dict) -> None:
        self.table = d["table"].to(self.device).clone()
        self.surface.load_state_dict(d["surface"], self.device)
        self.free.load_state_dict(d["free"], self.device)
