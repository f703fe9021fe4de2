"""glibc malloc tuning for the CPU training path (a no-op elsewhere).

The training step allocates and frees tens of 25 MB temporaries per iteration. glibc returns
such blocks to the OS (mmap above the threshold, trim of the heap top), so every step faults the
pages in again; keeping them in the heap saved ~12% CPU per step here, about what jemalloc gives
(``notes/cpu_perf.md`` §5). Call once at start-up, before the first large allocation.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

logger = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 2**20  # glibc's cap on 64-bit (HEAP_MAX_SIZE / 2)


def tune_glibc_malloc(top_pad_bytes: int = 256 * 2**20) -> bool:
    """Keep large freed blocks in the heap instead of unmapping them.

    Args:
        top_pad_bytes: Extra bytes requested from the OS whenever the heap grows.

    Returns:
        True when glibc accepted the settings (False on other platforms or allocators).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = all(
        mallopt(param, value) == 1
        for param, value in (
            (_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX),
            (_M_TRIM_THRESHOLD, 2**31 - 1),
            (_M_TOP_PAD, int(top_pad_bytes)),
        )
    )
    if not ok:
        logger.warning("glibc mallopt refused the allocator settings")
    return ok
