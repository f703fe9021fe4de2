"""A keyframe store with a RAM cap: older keyframes' images spill to disk and are read back
for training at a reduced rate.

The cap (``ram_cap_mb`` on the image bytes and/or ``max_in_ram`` keyframes) fixes the number of
image rows; ids, poses, intrinsics and timestamps stay in RAM by slot as in
:class:`KeyframeStore`. The newest keyframes own a row (*resident*); one more spills the oldest
resident keyframe to files (``storage.spill``); spilled keyframes take turns in a small
read-back cache (``storage.residency``). ``slots()`` lists the keyframes whose images are in
RAM now and ``read_back_step()`` (once per training step) loads the next few spilled ones, so
the trainer keeps sampling every keyframe, spilled ones less often. Pixel lookups of any live
slot still work (spilled ones through a memory map, slower), which mesh culling relies on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.depth_quanta import metres_from_quanta
from ngm_service.core.errors import InvalidInput
from ngm_service.storage.config import StorageConfig
from ngm_service.storage.keyframes import DEPTH_UNIT_M, KeyframeStore, StoreStats, _pad
from ngm_service.storage.residency import Residency
from ngm_service.storage.spill import SpillFolder

BYTES_PER_PIXEL = 5
"""RAM bytes of one stored pixel: rgb uint8 x 3 + depth uint16."""
SPILL_SUBDIR = "spill"
"""Folder of the spill files under the service's data dir."""


def build_keyframe_store(cfg: StorageConfig, device: torch.device | str = "cpu") -> KeyframeStore:
    """The store ``cfg`` asks for: uncapped, or capped and spilling to ``<data_dir>/spill``
    (to a private temporary directory without a data dir)."""
    if cfg.keyframe_ram_mb is None and cfg.max_keyframes_in_ram is None:
        return KeyframeStore(device=device)
    return CappedKeyframeStore(
        device=device,
        ram_cap_mb=cfg.keyframe_ram_mb,
        max_in_ram=cfg.max_keyframes_in_ram,
        spill_dir=None if cfg.data_dir is None else Path(cfg.data_dir) / SPILL_SUBDIR,
        read_back_keyframes=cfg.read_back_keyframes,
        reads_per_step=cfg.spill_reads_per_step,
    )


class CappedKeyframeStore(KeyframeStore):
    """:class:`KeyframeStore` whose image rows in RAM are capped (see module doc).

    Args:
        initial_capacity: Slots (and image rows, up to the cap) allocated at first.
        device: Where the image rows live.
        depth_unit_m: Depth quantum of the uint16 storage.
        ram_cap_mb: Cap of the image rows in RAM, MiB (read-back rows count); None = no MiB cap.
        max_in_ram: Cap of the keyframes with images in RAM (at least 2); None = no count cap.
        spill_dir: Root of the spill folders; None = a private temporary directory.
        read_back_keyframes: Rows of the read-back cache (at most half of the capped rows).
        reads_per_step: Spilled keyframes read from disk per ``read_back_step``.
    """

    def __init__(
        self,
        initial_capacity: int = 16,
        device: torch.device | str = "cpu",
        depth_unit_m: float = DEPTH_UNIT_M,
        *,
        ram_cap_mb: float | None = None,
        max_in_ram: int | None = None,
        spill_dir: Path | str | None = None,
        read_back_keyframes: int = 4,
        reads_per_step: int = 1,
    ) -> None:
        if ram_cap_mb is None and max_in_ram is None:
            raise ValueError("a capped store needs ram_cap_mb or max_in_ram")
        if ram_cap_mb is not None and not ram_cap_mb > 0:
            raise ValueError(f"ram_cap_mb must be > 0, got {ram_cap_mb}")
        if max_in_ram is not None and max_in_ram < 2:
            raise ValueError(f"max_in_ram must be >= 2 (one resident, one read back): {max_in_ram}")
        self.ram_cap_mb, self.max_in_ram = ram_cap_mb, max_in_ram
        self._cache_wanted = max(1, int(read_back_keyframes))
        self.reads_per_step = max(1, int(reads_per_step))
        self.spill = SpillFolder(spill_dir)
        super().__init__(initial_capacity, device, depth_unit_m)

    def _clear(self) -> None:
        super()._clear()
        self._res: Residency | None = None
        self._row = torch.zeros(0, dtype=torch.long)  # image row of each slot, -1 = none
        self._row_capacity = 0
        self.spill.clear()

    def close(self) -> None:
        """Remove the spill files and their folder (the store must not be used afterwards)."""
        self.spill.close()

    # ------------------------------------------------------------------- mutation
    def _set_size(self, H: int, W: int) -> None:
        if self._hw is None:
            self._res = self._residency(H, W)  # before the size is fixed: a refusal repeats
        super()._set_size(H, W)

    def _residency(self, H: int, W: int) -> Residency:
        per_kf = H * W * BYTES_PER_PIXEL
        caps = [] if self.max_in_ram is None else [self.max_in_ram]
        if self.ram_cap_mb is not None:
            caps.append(int(self.ram_cap_mb * 2**20 // per_kf))
        rows = min(caps)
        if rows < 2:
            raise InvalidInput(
                f"storage.keyframe_ram_mb={self.ram_cap_mb} holds {rows} keyframes of {H}x{W} "
                f"({per_kf / 2**20:.3g} MiB each); a capped store needs room for 2"
            )
        cache = min(self._cache_wanted, rows // 2)
        return Residency(rows - cache, cache)

    def _grow(self, capacity: int) -> None:
        self._row = _pad(self._row, capacity - self.capacity, -1)
        self._grow_slots(capacity - self.capacity)
        self.capacity = capacity

    def _ensure_rows(self, rows: int) -> None:
        """Image rows up to ``rows`` allocated (growth by doubling, never beyond the cap)."""
        if rows <= self._row_capacity:
            return
        assert self._res is not None
        target = min(self._res.rows, max(rows, self._initial, 2 * self._row_capacity))
        if self._row_capacity == 0:
            self._alloc_images()
        n = target - self._row_capacity
        self._rgb, self._depth = _pad(self._rgb, n), _pad(self._depth, n)
        self._row_capacity = target

    def _image_row(self, slot: int, kid: int) -> int:
        """Row for a keyframe's new images: the newest resident one (spills the oldest)."""
        res = self._res
        assert res is not None
        if slot in res.resident:  # re-added while resident: same row, newest again
            res.resident.move_to_end(slot)
            return res.resident[slot]
        victim = res.to_spill()
        if victim is not None:  # written first, so that a failed write changes nothing
            self.spill.write(int(self._ids[victim]), *self._row_arrays(res.resident[victim]))
            res.spill(victim)
            self._row[victim] = -1
        if kid in self._slot_of:  # re-added while spilled: its files are stale
            self._drop_images(slot, kid)
        row = res.place(slot)
        self._ensure_rows(res.rows_used)
        self._row[slot] = row
        return row

    def _drop_images(self, slot: int, kid: int) -> None:
        assert self._res is not None
        _, had_files = self._res.drop(slot)
        self._row[slot] = -1
        if had_files:
            self.spill.delete(kid)

    def remove(self, keyframe_id: int) -> None:
        """Forget a keyframe: its slot, its row and its spill files."""
        slot = self._slot_of.get(int(keyframe_id))
        super().remove(keyframe_id)
        if slot is not None:
            self._drop_images(slot, int(keyframe_id))

    def read_back_step(self) -> int:
        """Load the next spilled keyframes into the read-back cache (once per training step,
        before sampling); returns how many were read from disk."""
        if self._res is None:
            return 0
        loads = self._res.read_backs(self.reads_per_step)
        self._ensure_rows(self._res.rows_used)
        for rb in loads:
            if rb.displaced is not None:
                self._row[rb.displaced] = -1
            rgb, q = self.spill.read(int(self._ids[rb.slot]))
            self._rgb[rb.row] = torch.from_numpy(rgb).to(self.device)
            self._depth[rb.row] = torch.from_numpy(q).to(self.device)
            self._row[rb.slot] = rb.row
            self._wrote_row(rb.row)
        return len(loads)

    # ---------------------------------------------------------------- inspection
    def _slot_arrays(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        row = int(self._row[slot])
        return self._row_arrays(row) if row >= 0 else self.spill.read(int(self._ids[slot]))

    def memory_mb(self) -> float:
        """Allocated bytes of every RAM tensor (image rows and per-slot data), MiB."""
        return super().memory_mb() + self._row.numel() * 8 / 2**20

    def stats(self) -> StoreStats:
        """Counts and sizes of the images in RAM and on disk."""
        if self._res is None:
            return StoreStats(0, image_ram_mb=self.image_ram_mb())
        res = self._res
        return StoreStats(
            len(res.resident),
            len(res.spilled),
            len(res.cached),
            self.image_ram_mb(),
            self.spill.bytes_on_disk / 2**20,
        )

    def slots(self) -> Tensor:
        """``[K]`` long slots whose images are in RAM now (resident and read back), ascending."""
        return torch.nonzero(self._row >= 0, as_tuple=True)[0]

    def rows(self, slots: Tensor) -> Tensor:
        """``[K]`` long image row of each slot (-1: its images are on disk only)."""
        return self._row[slots.cpu()]

    def depth_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M]`` float32 depth in metres at integer pixels of any live slot (0 = missing)."""
        q = self._gather(self._depth.view(-1), "depth", slots, v, u)
        return metres_from_quanta(q, self.depth_unit_m)

    def rgb_at(self, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """``[M, 3]`` float32 colour in [0, 1] at integer pixels of any live slot."""
        return self._gather(self._rgb.view(-1, 3), "rgb", slots, v, u).float() / 255.0

    def _gather(self, table: Tensor, kind: str, slots: Tensor, v: Tensor, u: Tensor) -> Tensor:
        """One batched gather from the rows; pixels of keyframes without a row from disk."""
        slots, v, u = slots.cpu(), v.cpu(), u.cpu()
        rows = self._row[slots]
        miss = rows < 0
        out = table.index_select(0, self._flat(rows.clamp_min(0), v, u))
        if not bool(miss.any()):
            return out
        idx = torch.nonzero(miss, as_tuple=True)[0]
        missed = slots[idx]
        for s in missed.unique().tolist():
            j = idx[missed == s]
            values = self.spill.pixels(int(self._ids[s]), kind, v[j].numpy(), u[j].numpy())
            out[j.to(out.device)] = torch.from_numpy(values).to(out.device)
        return out

    # --------------------------------------------------------------------- state
    def _live_images(self, live: Tensor) -> tuple[Tensor, Tensor]:
        # every image in memory at once (a checkpoint holds them all): spilled ones read back
        H, W = self.image_hw
        rgb = torch.empty(len(live), H, W, 3, dtype=torch.uint8)
        depth = torch.empty(len(live), H, W, dtype=torch.int16)
        for i, s in enumerate(live.tolist()):
            a_rgb, a_depth = self._slot_arrays(s)
            rgb[i], depth[i] = torch.from_numpy(a_rgb), torch.from_numpy(a_depth)
        return rgb, depth

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`: oldest first, so the oldest spill again."""
        self.depth_unit_m = float(d["depth_unit_m"])
        self._clear()
        if d["hw"] is not None:
            self._set_size(*(int(x) for x in d["hw"]))
        n = int(d["ids"].numel())
        age = d.get("age")
        for i in torch.argsort(age).tolist() if age is not None else range(n):
            self._store(
                int(d["ids"][i]),
                d["rgb"][i],
                d["depth"][i],
                d["T_W_C"][i],
                d["intr"][i],
                float(d["timestamps"][i]),
            )
