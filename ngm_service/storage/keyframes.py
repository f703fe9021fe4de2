"""Compact, growable keyframe store (the trainer's :class:`KeyframeSource`).

Images live in dense slot tensors on CPU (by default): RGB uint8 ``[S, H, W, 3]`` and depth
uint16 ``[S, H, W]`` in units of ``depth_unit_m`` (0.25 mm, so 16.38 m at most; deeper values are
stored as missing). The capacity doubles when full, removed keyframes free their slot for
reuse, and there is no upper limit other than memory. Poses are the current graph poses.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.errors import InvalidInput, UnknownKeyframe
from ngm_service.core.types import Keyframe

DEPTH_UNIT_M = 2.5e-4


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
        self._hw: tuple[int, int] | None = None
        self._slot_of: dict[int, int] = {}
        self.capacity = 0
        self._rgb = torch.zeros(0, 0, 0, 3, dtype=torch.uint8)
        self._depth = torch.zeros(0, 0, 0, dtype=torch.int16)
        self._ids = torch.zeros(0, dtype=torch.long)
        self._T_W_C = torch.zeros(0, 4, 4, dtype=torch.float64)
        self._intr = torch.zeros(0, 4)
        self._timestamps = torch.zeros(0, dtype=torch.float64)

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
        if self._hw is None:
            self._hw = (H, W)
        elif self._hw != (H, W):
            raise InvalidInput(f"image size {(H, W)} differs from the store's {self._hw}")
        slot = self._slot_of.get(int(kf.keyframe_id))
        if slot is None:
            slot = self._free_slot()
        q = np.where(np.isfinite(depth) & (depth > 0), np.round(depth / self.depth_unit_m), 0)
        q = np.where(q > 65535, 0, q).astype(np.uint16)
        self._rgb[slot] = torch.from_numpy(rgb).to(self.device)
        self._depth[slot] = torch.from_numpy(q.view(np.int16)).to(self.device)
        self._ids[slot] = int(kf.keyframe_id)
        self._T_W_C[slot] = torch.from_numpy(np.asarray(kf.T_W_C, np.float64))
        it = kf.intrinsics
        self._intr[slot] = torch.tensor([it.fx, it.fy, it.cx, it.cy], dtype=torch.float32)
        self._timestamps[slot] = float(kf.timestamp_s)
        self._slot_of[int(kf.keyframe_id)] = slot
        return slot

    def _free_slot(self) -> int:
        free = torch.nonzero(self._ids < 0, as_tuple=True)[0]
        if free.numel():
            return int(free[0])
        self._grow(max(self._initial, 2 * self.capacity))
        return self._free_slot()

    def _grow(self, capacity: int) -> None:
        H, W = self._hw or (0, 0)
        n = capacity - self.capacity

        def pad(t: Tensor, shape: tuple, fill=0) -> Tensor:
            return torch.cat([t, torch.full((n, *shape), fill, dtype=t.dtype, device=t.device)])

        if self.capacity == 0:  # image size is known only from the first keyframe
            self._rgb = torch.zeros(0, H, W, 3, dtype=torch.uint8, device=self.device)
            self._depth = torch.zeros(0, H, W, dtype=torch.int16, device=self.device)
        self._rgb = pad(self._rgb, (H, W, 3))
        self._depth = pad(self._depth, (H, W))
        self._ids = pad(self._ids, (), -1)
        self._T_W_C = pad(self._T_W_C, (4, 4))
        self._intr = pad(self._intr, (4,))
        self._timestamps = pad(self._timestamps, ())
        self.capacity = capacity

    def remove(self, keyframe_id: int) -> None:
        """Forget a keyframe and free its slot (unknown ids raise :class:`UnknownKeyframe`)."""
        slot = self._slot_of.pop(int(keyframe_id), None)
        if slot is None:
            raise UnknownKeyframe(f"keyframe {keyframe_id} is not stored")
        self._ids[slot] = -1

    def set_pose(self, keyframe_id: int, T_W_C: np.ndarray) -> None:
        """Set the current (graph) pose of a stored keyframe."""
        slot = self._slot_of.get(int(keyframe_id))
        if slot is None:
            raise UnknownKeyframe(f"keyframe {keyframe_id} is not stored")
        self._T_W_C[slot] = torch.from_numpy(np.asarray(T_W_C, np.float64))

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
        q = self._depth[self.slot(keyframe_id)].cpu().numpy().view(np.uint16)
        return q.astype(np.float32) * np.float32(self.depth_unit_m)

    def rgb_image(self, keyframe_id: int) -> np.ndarray:
        """uint8 ``[H, W, 3]`` colour of a stored keyframe."""
        return self._rgb[self.slot(keyframe_id)].cpu().numpy().copy()

    def memory_mb(self) -> float:
        """Allocated bytes of every slot tensor, MiB."""
        ts = (self._rgb, self._depth, self._ids, self._T_W_C, self._intr, self._timestamps)
        return sum(t.numel() * t.element_size() for t in ts) / 2**20

    # ------------------------------------------------------- KeyframeSource protocol
    @property
    def image_hw(self) -> tuple[int, int]:
        """``(H, W)`` of the stored images ((0, 0) before the first keyframe)."""
        return self._hw or (0, 0)

    def slots(self) -> Tensor:
        """``[K]`` long live slots (ascending)."""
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

    def _flat(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        H, W = self.image_hw
        return ((slots.to(self.device) * H + v.to(self.device)) * W + u.to(self.device)).long()

    def depth_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M]`` float32 depth in metres at integer pixels (0 = missing)."""
        q = self._depth.view(-1).index_select(0, self._flat(slots, v, u))
        return q.to(torch.int32).bitwise_and(0xFFFF).float() * self.depth_unit_m

    def rgb_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M, 3]`` float32 colour in [0, 1] at integer pixels."""
        c = self._rgb.view(-1, 3).index_select(0, self._flat(slots, v, u))
        return c.float() / 255.0

    # --------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Live keyframes only (slot layout is not preserved)."""
        live = self.slots()
        return {
            "hw": self._hw,
            "depth_unit_m": self.depth_unit_m,
            "ids": self._ids[live].clone(),
            "rgb": self._rgb[live].cpu().clone(),
            "depth": self._depth[live].cpu().clone(),
            "T_W_C": self._T_W_C[live].clone(),
            "intr": self._intr[live].clone(),
            "timestamps": self._timestamps[live].clone(),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        n = int(d["ids"].numel())
        self.__init__(max(self._initial, n), self.device, d["depth_unit_m"])
        self._hw = tuple(d["hw"]) if d["hw"] is not None else None
        if n == 0:
            return
        self._grow(max(self._initial, n))
        self._rgb[:n] = d["rgb"].to(self.device)
        self._depth[:n] = d["depth"].to(self.device)
        self._ids[:n] = d["ids"]
        self._T_W_C[:n] = d["T_W_C"]
        self._intr[:n] = d["intr"]
        self._timestamps[:n] = d["timestamps"]
        self._slot_of = {int(k): i for i, k in enumerate(d["ids"].tolist())}
