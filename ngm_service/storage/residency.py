"""Which keyframes of a RAM-capped store hold an image row, and which live on disk.

Pure bookkeeping of slots and rows (no tensors, no files): the store moves the pixels. A capped
store has ``resident_rows + cache_rows`` image rows. The newest keyframes are *resident* (own a
row); adding one more when the resident rows are full *spills* the oldest resident keyframe.
Spilled keyframes take turns (round robin, oldest first) in the *read-back cache*: every
training step loads at most a few of them into cache rows, displacing the ones loaded longest
ago, so the trainer still sees every keyframe, spilled ones at a reduced rate.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ReadBack:
    """One spilled keyframe to load: its slot, the cache row, the slot that row held (or None)."""

    slot: int
    row: int
    displaced: int | None


class Residency:
    """Rows of resident and cached keyframes, and the spilled keyframes' turn order.

    Args:
        resident_rows: Rows of the newest keyframes (at least 1).
        cache_rows: Rows of the read-back cache (at least 1).
    """

    def __init__(self, resident_rows: int, cache_rows: int) -> None:
        if resident_rows < 1 or cache_rows < 1:
            raise ValueError("a capped store needs at least one resident and one cache row")
        self.resident_rows, self.cache_rows = int(resident_rows), int(cache_rows)
        self.resident: OrderedDict[int, int] = OrderedDict()  # slot -> row, oldest first
        self.cached: OrderedDict[int, int] = OrderedDict()  # slot -> row, oldest load first
        self.spilled: dict[int, None] = {}  # every slot on disk (cached ones too), by age
        self._turns: deque[int] = deque()
        self._free: list[int] = []
        self.rows_used = 0

    @property
    def rows(self) -> int:
        """Image rows the store may allocate at most."""
        return self.resident_rows + self.cache_rows

    def to_spill(self) -> int | None:
        """The resident slot that must go to disk before one more keyframe fits (None: fits)."""
        if len(self.resident) < self.resident_rows:
            return None
        return next(iter(self.resident))

    def spill(self, slot: int) -> int:
        """Mark a resident slot as spilled (its files are written); returns its freed row."""
        row = self.resident.pop(slot)
        self._free.append(row)
        self.spilled[slot] = None
        self._turns.append(slot)
        if len(self._turns) > 2 * len(self.spilled) + 16:  # stale turns of dropped slots
            self._turns = deque(self.spilled)
        return row

    def place(self, slot: int) -> int:
        """Make ``slot`` the newest resident keyframe; returns its row (call after ``to_spill``)."""
        if len(self.resident) >= self.resident_rows:
            raise RuntimeError("resident rows are full: spill first")
        row = self._take_row()
        self.resident[slot] = row
        return row

    def drop(self, slot: int) -> tuple[int | None, bool]:
        """Forget a slot: ``(freed row or None, whether it had spill files)``."""
        row = self.resident.pop(slot, None)
        if row is None:
            row = self.cached.pop(slot, None)
        if row is not None:
            self._free.append(row)
        had_files = slot in self.spilled
        self.spilled.pop(slot, None)
        return row, had_files

    def read_backs(self, n: int) -> list[ReadBack]:
        """The next up to ``n`` spilled keyframes to load into cache rows (their turns)."""
        out: list[ReadBack] = []
        n = min(int(n), self.cache_rows, len(self.spilled) - len(self.cached))
        budget = len(self._turns)
        while len(out) < n and budget > 0:
            budget -= 1
            slot = self._turns.popleft()
            if slot not in self.spilled:
                continue  # dropped since it was spilled
            self._turns.append(slot)
            if slot in self.cached:
                continue
            displaced = None
            if len(self.cached) >= self.cache_rows:
                displaced, row = self.cached.popitem(last=False)
            else:
                row = self._take_row()
            self.cached[slot] = row
            out.append(ReadBack(slot, row, displaced))
        return out

    def _take_row(self) -> int:
        if self._free:
            return self._free.pop()
        self.rows_used += 1
        return self.rows_used - 1
