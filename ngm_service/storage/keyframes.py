"""Compact, growable keyframe store (the trainer's :class:`KeyframeSource`).

Images live in dense slot tensors on CPU (by default): RGB uint8 ``[S, H, W, 3]`` and depth
uint16 ``[S, H, W]`` in units of ``depth_unit_m`` (0.25 mm, so 16.38 m at most; deeper values are
stored as missing). The capacity doubles when full, removed keyframes free their slot for
reuse, and there is no upper limit other than memory. Poses are the current graph poses.
``storage.capped_store`` adds a RAM cap (older keyframes spill to disk) on top of this class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.depth_quanta import metres_from_quanta
from ngm_service.core.errors import InvalidInput, UnknownKeyframe
from ngm_service.core.growth import grown
from ngm_service.core.types import Keyframe

DEPTH_UNIT_M = 2.5e-4


@dataclass(frozen=True)
class StoreStats:
    """Where the keyframe images are.

    Attributes:
        keyframes_in_ram: Keyframes that own an image row (all of them when uncapped).
        keyframes_spilled: Keyframes whose images live on disk.
        keyframes_read_back: Spilled keyframes with a copy in the read-back cache now.
        image_ram_mb: Allocated image rows in RAM, MiB.
        spill_mb: Spill files on disk, MiB.
    """

    keyframes_in_ram: int
    keyframes_spilled: int = 0
    keyframes_read_back: int = 0
    image_ram_mb: float = 0.0
    spill_mb: float = 0.0


class KeyframeStore:
    """Keyframe images, intrinsics and current poses by slot.

    Args:
        initial_capacity: Slots allocated at the first keyframe (grows by doubling).
        device: Where the images live (CPU keeps GPU memory for the fields).
        depth_unit_m: Depth quantum of the uint16 storage.
    """

    def __init__(
        self,
        initial_capacity: int = 16,
        device: torch.device | str = "cpu",
        depth_unit_m: float = DEPTH_UNIT_M,
    ) -> None:
        self.device = torch.device(device)
        self.depth_unit_m = float(depth_unit_m)
        self._initial = max(1, int(initial_capacity))
        self.version = 0
        """Incremented whenever keyframes, poses or image rows change (device mirrors)."""
        self._clear()

    def _clear(self) -> None:
        """Forget every keyframe (settings stay)."""
        self.version += 1
        self._row_gen: dict[int, int] = {}  # image row -> version of its last write
        self._hw: tuple[int, int] | None = None
        self._slot_of: dict[int, int] = {}
        self.capacity = 0
        self._rgb = torch.zeros(0, 0, 0, 3, dtype=torch.uint8)
        self._depth = torch.zeros(0, 0, 0, dtype=torch.int16)
        self._ids = torch.zeros(0, dtype=torch.long)
        self._age = torch.zeros(0, dtype=torch.long)  # insertion order, kept by checkpoints
        self._next_age = 0
        self._T_W_C = torch.zeros(0, 4, 4, dtype=torch.float64)
        self._intr = torch.zeros(0, 4)
        self._timestamps = torch.zeros(0, dtype=torch.float64)

    def close(self) -> None:
        """Release files the store holds (none here; see ``capped_store``)."""

    # ------------------------------------------------------------------- mutation
    def add(self, kf: Keyframe) -> int:
        """Store a keyframe; returns its slot.

        Re-adding a stored id replaces its content in the same slot.

        Raises:
            InvalidInput: Wrong shapes/dtypes, or an image size different from the first one.
        """
        rgb = np.asarray(kf.rgb)
        depth = np.asarray(kf.depth_m, np.float32)
        H, W = depth.shape if depth.ndim == 2 else (-1, -1)
        if rgb.shape != (H, W, 3) or rgb.dtype != np.uint8:
            raise InvalidInput("rgb must be uint8 [H, W, 3] matching depth_m [H, W]")
        self._set_size(H, W)
        q = np.where(np.isfinite(depth) & (depth > 0), np.round(depth / self.depth_unit_m), 0)
        q = np.where(q > 65535, 0, q).astype(np.uint16)
        it = kf.intrinsics
        return self._store(
            int(kf.keyframe_id),
            torch.from_numpy(rgb),
            torch.from_numpy(q.view(np.int16)),
            torch.from_numpy(np.asarray(kf.T_W_C, np.float64)),
            torch.tensor([it.fx, it.fy, it.cx, it.cy], dtype=torch.float32),
            float(kf.timestamp_s),
        )

    def _set_size(self, H: int, W: int) -> None:
        """Fix the image size at the first keyframe; refuse a different one later."""
        if self._hw is None:
            self._hw = (H, W)
        elif self._hw != (H, W):
            raise InvalidInput(f"image size {(H, W)} differs from the store's {self._hw}")

    def _store(
        self, kid: int, rgb: Tensor, q: Tensor, T_W_C: Tensor, intr: Tensor, ts: float
    ) -> int:
        """Write one keyframe (colour, int16-viewed depth quanta, pose, intrinsics, time)."""
        slot = self._slot_of.get(kid)
        if slot is None:
            slot = self._free_slot()
        row = self._image_row(slot, kid)
        self._rgb[row] = rgb.to(self.device)
        self._depth[row] = q.to(self.device)
        self._wrote_row(row)
        self._ids[slot] = kid
        self._T_W_C[slot] = T_W_C
        self._intr[slot] = intr
        self._timestamps[slot] = ts
        self._age[slot] = self._next_age
        self._next_age += 1
        self._slot_of[kid] = slot
        return slot

    def _wrote_row(self, row: int) -> None:
        self.version += 1
        self._row_gen[row] = self.version

    def _image_row(self, slot: int, kid: int) -> int:
        """Row of the image tensors that holds ``slot``'s images (here: the slot itself)."""
        del kid
        return slot

    def _free_slot(self) -> int:
        free = torch.nonzero(self._ids < 0, as_tuple=True)[0]
        if free.numel():
            return int(free[0])
        self._grow(max(self._initial, 2 * self.capacity))
        return self._free_slot()

    def _grow(self, capacity: int) -> None:
        n = capacity - self.capacity
        if self.capacity == 0:  # image size is known only from the first keyframe
            self._alloc_images()
        self._rgb, self._depth = _pad(self._rgb, n), _pad(self._depth, n)
        self._grow_slots(n)
        self.capacity = capacity

    def _alloc_images(self) -> None:
        H, W = self._hw or (0, 0)
        self._rgb = torch.zeros(0, H, W, 3, dtype=torch.uint8, device=self.device)
        self._depth = torch.zeros(0, H, W, dtype=torch.int16, device=self.device)

    def _grow_slots(self, n: int) -> None:
        """Append ``n`` free slots to the per-slot tensors."""
        self._ids = _pad(self._ids, n, -1)
        self._age = _pad(self._age, n)
        self._T_W_C = _pad(self._T_W_C, n)
        self._intr = _pad(self._intr, n)
        self._timestamps = _pad(self._timestamps, n)

    def remove(self, keyframe_id: int) -> None:
        """Forget a keyframe and free its slot (unknown ids raise :class:`UnknownKeyframe`)."""
        slot = self._slot_of.pop(int(keyframe_id), None)
        if slot is None:
            raise UnknownKeyframe(f"keyframe {keyframe_id} is not stored")
        self._ids[slot] = -1
        self.version += 1

    def set_pose(self, keyframe_id: int, T_W_C: np.ndarray) -> None:
        """Set the current (graph) pose of a stored keyframe."""
        slot = self._slot_of.get(int(keyframe_id))
        if slot is None:
            raise UnknownKeyframe(f"keyframe {keyframe_id} is not stored")
        self._T_W_C[slot] = torch.from_numpy(np.asarray(T_W_C, np.float64))
        self.version += 1

    def read_back_step(self) -> int:
        """Load spilled keyframes for the next training step; returns how many were read
        (always 0 here: nothing spills without a cap)."""
        return 0

    # ---------------------------------------------------------------- inspection
    def __contains__(self, keyframe_id: object) -> bool:
        return isinstance(keyframe_id, (int, np.integer)) and int(keyframe_id) in self._slot_of

    def __len__(self) -> int:
        return len(self._slot_of)

    def ids(self) -> list[int]:
        """Stored keyframe ids (ascending)."""
        return sorted(self._slot_of)

    def slot(self, keyframe_id: int) -> int:
        """Slot of a stored keyframe."""
        return self._slot_of[int(keyframe_id)]

    def pose(self, keyframe_id: int) -> np.ndarray:
        """Current float64 ``T_W_C`` of a stored keyframe."""
        return self._T_W_C[self.slot(keyframe_id)].numpy().copy()

    def depth_image(self, keyframe_id: int) -> np.ndarray:
        """float32 ``[H, W]`` depth in metres of a stored keyframe (0 = missing)."""
        q = self._slot_arrays(self.slot(keyframe_id))[1].view(np.uint16)
        return q.astype(np.float32) * np.float32(self.depth_unit_m)

    def rgb_image(self, keyframe_id: int) -> np.ndarray:
        """uint8 ``[H, W, 3]`` colour of a stored keyframe."""
        return self._slot_arrays(self.slot(keyframe_id))[0].copy()

    def _slot_arrays(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb uint8 [H, W, 3], depth quanta int16 [H, W])`` of a live slot (views)."""
        return self._row_arrays(slot)

    def _row_arrays(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        return self._rgb[row].cpu().numpy(), self._depth[row].cpu().numpy()

    def memory_mb(self) -> float:
        """Allocated bytes of every RAM tensor (images and per-slot data), MiB."""
        ts = (self._rgb, self._depth, self._ids, self._age, self._T_W_C, self._intr)
        return sum(t.numel() * t.element_size() for t in (*ts, self._timestamps)) / 2**20

    def image_ram_mb(self) -> float:
        """Allocated bytes of the image tensors, MiB."""
        return (self._rgb.numel() + 2 * self._depth.numel()) / 2**20

    def stats(self) -> StoreStats:
        """Counts and sizes of the images in RAM and on disk."""
        return StoreStats(len(self), image_ram_mb=self.image_ram_mb())

    # ------------------------------------------------------- KeyframeSource protocol
    @property
    def image_hw(self) -> tuple[int, int]:
        """``(H, W)`` of the stored images ((0, 0) before the first keyframe)."""
        return self._hw or (0, 0)

    def slots(self) -> Tensor:
        """``[K]`` long slots to train on (ascending): here every live one."""
        return torch.nonzero(self._ids >= 0, as_tuple=True)[0]

    def all_slots(self) -> Tensor:
        """``[K]`` long slots of every live keyframe (ascending)."""
        return torch.nonzero(self._ids >= 0, as_tuple=True)[0]

    def slot_ids(self, slots: Tensor) -> Tensor:
        """``[K]`` keyframe ids in ``slots``."""
        return self._ids[slots.cpu()]

    def poses_W_C(self, slots: Tensor) -> Tensor:
        """``[K, 4, 4]`` float32 current poses."""
        return self._T_W_C[slots.cpu()].float()

    def intrinsics(self, slots: Tensor) -> Tensor:
        """``[K, 4]`` float32 ``(fx, fy, cx, cy)``."""
        return self._intr[slots.cpu()]

    def rows(self, slots: Tensor) -> Tensor:
        """``[K]`` long image row of each slot (here the slot itself)."""
        return slots

    def image_tables(self) -> tuple[Tensor, Tensor]:
        """``(rgb uint8 [R, H, W, 3], depth [R, H, W])`` image rows; depth as int16-viewed
        uint16 quanta of ``depth_unit_m`` (the tensors themselves: do not write them)."""
        return self._rgb, self._depth

    def row_generations(self) -> dict[int, int]:
        """Image row -> :attr:`version` of its last write (a mirror copies changed rows)."""
        return dict(self._row_gen)

    def _flat(self, rows: Tensor, v: Tensor, u: Tensor) -> Tensor:
        H, W = self.image_hw
        return ((rows.to(self.device) * H + v.to(self.device)) * W + u.to(self.device)).long()

    def depth_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M]`` float32 depth in metres at integer pixels (0 = missing)."""
        q = self._depth.view(-1).index_select(0, self._flat(slots, v, u))
        return metres_from_quanta(q, self.depth_unit_m)

    def rgb_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M, 3]`` float32 colour in [0, 1] at integer pixels."""
        c = self._rgb.view(-1, 3).index_select(0, self._flat(slots, v, u))
        return c.float() / 255.0

    # --------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Live keyframes only (slot layout is not preserved)."""
        live = self.all_slots()
        rgb, depth = self._live_images(live)
        return {
            "hw": self._hw,
            "depth_unit_m": self.depth_unit_m,
            "ids": self._ids[live].clone(),
            "rgb": rgb,
            "depth": depth,
            "T_W_C": self._T_W_C[live].clone(),
            "intr": self._intr[live].clone(),
            "timestamps": self._timestamps[live].clone(),
            "age": self._age[live].clone(),
        }

    def _live_images(self, live: Tensor) -> tuple[Tensor, Tensor]:
        """``(rgb [K, H, W, 3], depth quanta [K, H, W])`` CPU copies of ``live`` slots."""
        return self._rgb[live].cpu().clone(), self._depth[live].cpu().clone()

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict` (older ones without ``age`` too)."""
        n = int(d["ids"].numel())
        self.depth_unit_m = float(d["depth_unit_m"])
        self._clear()
        if d["hw"] is not None:
            self._set_size(*(int(x) for x in d["hw"]))
        if n == 0:
            return
        self._grow(max(self._initial, n))
        self._rgb[:n] = d["rgb"].to(self.device)
        self._depth[:n] = d["depth"].to(self.device)
        self._ids[:n] = d["ids"]
        self._T_W_C[:n] = d["T_W_C"]
        self._intr[:n] = d["intr"]
        self._timestamps[:n] = d["timestamps"]
        self._age[:n] = d["age"] if "age" in d else torch.arange(n)
        self._next_age = int(self._age[:n].max()) + 1
        self._slot_of = {int(k): i for i, k in enumerate(d["ids"].tolist())}
        for row in range(n):
            self._wrote_row(row)


def _pad(t: Tensor, n: int, fill: float = 0) -> Tensor:
    """``t`` with ``n`` rows of ``fill`` appended."""
    return grown(t, t.shape[0] + n, fill)
