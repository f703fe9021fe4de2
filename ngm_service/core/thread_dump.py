"""Where a thread is, for a log line: a shutdown that cannot wait for a busy thread says what
it was doing (a compile, a checkpoint write), so that a slow stop can be told from a hang."""

from __future__ import annotations

import logging
import sys
import threading
import traceback

logger = logging.getLogger(__name__)

MAX_FRAMES = 12
"""Innermost stack frames logged."""


def thread_stack(thread: threading.Thread, max_frames: int = MAX_FRAMES) -> str:
    """The innermost ``max_frames`` frames of ``thread``'s stack ("" when it has ended)."""
    frame = sys._current_frames().get(thread.ident or -1)
    if frame is None:
        return ""
    return "".join(traceback.format_stack(frame)[-max_frames:])


def log_busy_thread(thread: threading.Thread, what: str) -> None:
    """Log a warning ``what`` with ``thread``'s name and stack."""
    logger.warning("%s (thread %s), at:\n%s", what, thread.name, thread_stack(thread).rstrip())
