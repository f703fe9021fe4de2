"""Process-wide set-up of an ``ngm-service`` command: logging to stderr and the allocator.

Shared by ``app.serve`` and ``demo.main``; only commands call it, never a library user's code.
"""

from __future__ import annotations

import logging
import sys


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
