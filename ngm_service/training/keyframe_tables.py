"""The keyframes a training step samples, resident on the training device.

The keyframe store lives on the host (spill files, checkpoints, pixel lookups for mesh
culling). On CUDA, looking pixels up there costs a host round trip per lookup: the indices go
to the host and the values come back, several times a step. :class:`KeyframeMirror` keeps a
copy of the store's image rows, poses and intrinsics on the device and refreshes it only when
the store's ``version`` changes (a keyframe added or removed, a graph update, a spilled
keyframe read back), copying only the image rows written since. On the store's own device it
copies nothing: the tables are the store's tensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ngm_service.core.depth_quanta import metres_from_quanta
from ngm_service.core.protocols import KeyframeSource


@dataclass(frozen=True)
class KeyframeTables:
    """Poses, intrinsics and pixels of the ``K`` trainable keyframes, on one device.

    Attributes:
        T_W_K: ``[K, 4, 4]`` float32 current poses.
        intr: ``[K, 4]`` float32 ``(fx, fy, cx, cy)``.
        rows: ``[K]`` long image row of each keyframe in ``rgb`` / ``depth``.
        rgb: ``[R * H * W, 3]`` uint8 pixels of every image row.
        depth: ``[R * H * W]`` depth pixels (int16-viewed quanta, or float32 metres).
        image_hw: ``(H, W)``.
        depth_unit_m: Quantum of ``depth``; 0 = float metres.
    """

    T_W_K: Tensor
    intr: Tensor
    rows: Tensor
    rgb: Tensor
    depth: Tensor
    image_hw: tuple[int, int]
    depth_unit_m: float

    def _flat(self, k: Tensor, v: Tensor, u: Tensor) -> Tensor:
        H, W = self.image_hw
        return (self.rows[k] * H + v) * W + u

    def depth_at(self, k: Tensor, v: Tensor, u: Tensor, lo: float, hi: float) -> Tensor:
        """``[M]`` z-depth in metres of keyframe ``k`` at pixel ``(v, u)``; 0 outside
        ``(lo, hi]`` or missing. All arguments are long tensors on the tables' device."""
        d = self.depth.index_select(0, self._flat(k, v, u))
        if self.depth_unit_m:
            d = metres_from_quanta(d, self.depth_unit_m)
        return torch.where((d > lo) & (d <= hi), d, torch.zeros_like(d))

    def rgb_at(self, k: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M, 3]`` float32 colour in [0, 1] of keyframe ``k`` at pixel ``(v, u)``."""
        return self.rgb.index_select(0, self._flat(k, v, u)).float() / 255.0


class KeyframeMirror:
    """:class:`KeyframeTables` of a keyframe source on ``device``, refreshed on change.

    Args:
        device: The training device.
    """

    def __init__(self, device: torch.device | str) -> None:
        self.device = torch.device(device)
        self._version: int | None = None
        self._source_id: int | None = None
        self._tables: KeyframeTables | None = None
        self._images: tuple[Tensor, Tensor] | None = None  # device copies (other device)
        self._gen: dict[int, int] = {}
        self.row_copies = 0
        """Image rows copied to the device so far (a count for tests and logs)."""

    def tables(self, source: KeyframeSource) -> KeyframeTables:
        """The source's trainable keyframes on the device (rebuilt only after a change)."""
        if self._tables is None or (id(source), source.version) != (
            self._source_id,
            self._version,
        ):
            self._tables = self._build(source)
            self._source_id, self._version = id(source), source.version
        return self._tables

    def _build(self, source: KeyframeSource) -> KeyframeTables:
        dev = self.device
        slots = source.slots()
        rgb, depth = self._image_rows(source)
        return KeyframeTables(
            T_W_K=source.poses_W_C(slots).to(dev),
            intr=source.intrinsics(slots).to(dev),
            rows=source.rows(slots).to(dev),
            rgb=rgb.reshape(-1, 3),
            depth=depth.reshape(-1),
            image_hw=tuple(source.image_hw),
            depth_unit_m=float(source.depth_unit_m),
        )

    def _image_rows(self, source: KeyframeSource) -> tuple[Tensor, Tensor]:
        rgb, depth = source.image_tables()
        if rgb.device == self.device:
            return rgb, depth
        if (
            self._images is None
            or self._images[0].shape != rgb.shape
            or (id(source) != self._source_id)
        ):
            self._images = (
                torch.empty_like(rgb, device=self.device),
                torch.empty_like(depth, device=self.device),
            )
            self._gen = {}
        gens = source.row_generations()
        changed = [r for r, g in gens.items() if self._gen.get(r) != g]
        if changed:
            idx = torch.tensor(changed, dtype=torch.long)
            self._images[0][idx.to(self.device)] = rgb[idx].to(self.device)
            self._images[1][idx.to(self.device)] = depth[idx].to(self.device)
            self.row_copies += len(changed)
        self._gen = gens
        return self._images
