"""The worker thread's niceness: set per thread, inherited by the threads it starts."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from ngm_service.core.thread_priority import lower_thread_priority

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux niceness")


def _nice(tid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, tid)


def test_niceness_applies_to_the_thread_and_its_children_only() -> None:
    seen: dict[str, int] = {}

    def child() -> None:
        seen["child"] = _nice(threading.get_native_id())

    def worker() -> None:
        seen["before"] = _nice(threading.get_native_id())
        seen["set"] = lower_thread_priority(seen["before"] + 5)
        seen["after"] = _nice(threading.get_native_id())
        seen["again"] = lower_thread_priority(seen["before"] + 2)  # already nicer: unchanged
        seen["after_again"] = _nice(threading.get_native_id())
        t = threading.Thread(target=child)
        t.start()
        t.join()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["set"] is True
    assert seen["after"] == min(19, seen["before"] + 5)
    assert seen["again"] is True and seen["after_again"] == seen["after"]
    assert seen["child"] == seen["after"]
    assert _nice(threading.get_native_id()) == seen["before"]  # this thread is untouched
    assert lower_thread_priority(0) is False
