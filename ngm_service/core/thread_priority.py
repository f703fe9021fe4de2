"""Lower the scheduling priority of the worker thread (training is background work).

On a 2-core CPU a training step keeps both cores busy for ~0.1 s; a query arriving meanwhile
shares them. Linux keeps a niceness per thread and new threads inherit it, so a nicer worker
thread (with the OpenMP team and compile threads it starts) leaves the cores to the query and
receive threads whenever those have work.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

logger = logging.getLogger(__name__)


def lower_thread_priority(niceness: int) -> bool:
    """Make the calling thread, and the threads it starts from now on, nicer (Linux only).

    Args:
        niceness: Added niceness, 0-19 (0: leave the thread as it is).

    Returns:
        Whether the niceness was set (false elsewhere than Linux or without permission).
    """
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + niceness)
    except OSError as exc:
        logger.debug("worker niceness not set: %s", exc)
        return False
    return True
