"""Interfaces between sibling layers (training reads keyframes that storage holds)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from torch import Tensor


@runtime_checkable
class KeyframeSource(Protocol):
    """What the trainer needs from the keyframe store.

    Keyframes are addressed by *slot* (a dense row of the store); ``slots()`` lists the live
    ones. Every image has the same size; intrinsics may differ per keyframe. Tensors come back on
    the store's device (CPU by default); the caller moves what it gathered.
    """

    @property
    def image_hw(self) -> tuple[int, int]:
        """``(H, W)`` of every stored image."""
        ...

    def __len__(self) -> int:
        """Number of live keyframes."""
        ...

    def slots(self) -> Tensor:
        """``[K]`` long: slots of the live keyframes (ascending)."""
        ...

    def slot_ids(self, slots: Tensor) -> Tensor:
        """``[K]`` long: keyframe ids held in ``slots``."""
        ...

    def poses_W_C(self, slots: Tensor) -> Tensor:
        """``[K, 4, 4]`` float32 current (graph-corrected) camera-to-world poses."""
        ...

    def intrinsics(self, slots: Tensor) -> Tensor:
        """``[K, 4]`` float32 ``(fx, fy, cx, cy)``."""
        ...

    def depth_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M]`` float32 z-depth in metres at integer pixels (0 = missing); long indices."""
        ...

    def rgb_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M, 3]`` float32 colour in [0, 1] at integer pixels; long indices."""
        ...

    @property
    def version(self) -> int:
        """Changes whenever keyframes, poses or image rows change."""
        ...

    @property
    def depth_unit_m(self) -> float:
        """Depth quantum of :meth:`image_tables`' depth; 0 = the depth is float metres."""
        ...

    def rows(self, slots: Tensor) -> Tensor:
        """``[K]`` long row of each slot in :meth:`image_tables` (-1: not in memory)."""
        ...

    def image_tables(self) -> tuple[Tensor, Tensor]:
        """``(rgb uint8 [R, H, W, 3], depth [R, H, W])`` image rows (read only)."""
        ...

    def row_generations(self) -> dict[int, int]:
        """Row -> :attr:`version` of its last write (a device mirror copies changed rows)."""
        ...
