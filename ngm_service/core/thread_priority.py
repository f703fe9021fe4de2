"""Lower the scheduling priority of background threads (training, torch.compile).

On a 2-core CPU a training step keeps both cores busy for ~0.1 s and a cold compile for
seconds; a query arriving meanwhile shares them. Linux keeps a niceness per thread and new
threads inherit it, so a nicer worker thread (with the OpenMP team it starts) and nicer compile
threads leave the cores to the query and receive threads whenever those have work.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

logger = logging.getLogger(__name__)


def lower_thread_priority(niceness: int) -> bool:
    """Give the calling thread (and the threads it starts from now on) at least ``niceness``.

    Idempotent: a thread already that nice or nicer is left as it is (niceness cannot be
    lowered again without privileges).

    Args:
        niceness: Target niceness, 0-19 (0: leave the thread as it is).

    Returns:
        Whether the thread now runs at ``niceness`` or nicer (false elsewhere than Linux, or
        without permission).
    """
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    try:
        if os.getpriority(os.PRIO_PROCESS, tid) < niceness:
            os.setpriority(os.PRIO_PROCESS, tid, niceness)
    except OSError as exc:
        logger.debug("thread niceness not set: %s", exc)
        return False
    return True
