"""glibc malloc tuning is safe to call (and a no-op off Linux/glibc)."""

from __future__ import annotations

import sys

from ngm_service.training.allocator import tune_glibc_malloc


def test_tune_glibc_malloc_is_harmless() -> None:
    ok = tune_glibc_malloc()
    assert isinstance(ok, bool)
    if not sys.platform.startswith("linux"):
        assert ok is False
    assert bytearray(64 * 2**20)[-1] == 0  # large allocations still work
