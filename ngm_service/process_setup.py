"""Process-wide set-up of an ``ngm-service`` command: logging to stderr, the allocator and
where compiled kernels are kept.

Shared by ``app.serve``, ``demo.main`` and ``warm_up.main``; only commands call it, never a
library user's code.
"""

from __future__ import annotations

import logging
import sys
from typing import Any


def setup_logging(level: str) -> None:
    """Log at ``level`` to stderr, one line per record with time, level and logger name; the
    secrets the process holds (the auth password) are masked in every record."""
    from ngm_service.core.redact import install_log_filter

    logging.basicConfig(
        level=level, stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    install_log_filter()


def tune_allocator() -> None:
    """Tune glibc malloc for the training step's large temporaries (process-wide)."""
    # glibc unmaps and re-faults the large training temporaries every step; keeping them in
    # the heap saves ~12% CPU per step (docs/profiles.md). Process-wide, so only here.
    from ngm_service.training.allocator import tune_glibc_malloc

    tune_glibc_malloc()


def use_kernel_cache(settings: Any) -> None:
    """Keep compiled kernels under the service's user cache (``core.compile_cache``; before
    numba or torch compile anything) and log where."""
    from ngm_service.core.compile_cache import use_kernel_cache as point_caches

    cache = point_caches(settings.cache_dir)
    logging.getLogger("ngm_service").info("%s", cache.describe())


def exit_now(code: int) -> None:
    """Flush the logs and stdio, then end the process with ``code`` without the interpreter's
    finalisation (``cli.entry`` says why). Only for a command whose work is all done."""
    import contextlib
    import os

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe: nothing left to say
            stream.flush()
    os._exit(code)
