"""A stop is bounded: a worker stuck in a step (a compile it waits for, a huge checkpoint) is
logged with its stack and left to the process's exit instead of holding the stop past a
supervisor's SIGKILL (``engine.stop_timeout_s``)."""

from __future__ import annotations

import logging
import threading
import time

from tiny_map import tiny_mapper, wall_keyframe

from ngm_service.engine import IngestKeyframe, MappingEngine
from ngm_service.engine.config import EngineConfig


def test_a_stuck_worker_does_not_hold_the_stop_and_the_log_says_where_it_is(
    monkeypatch, caplog
) -> None:
    mapper = tiny_mapper()
    engine = MappingEngine(mapper, EngineConfig(stop_timeout_s=1.0))
    engine.start()
    release, entered = threading.Event(), threading.Event()

    def stuck_train_step(*args, **kwargs):
        entered.set()
        release.wait(30.0)

    worker = engine._thread
    try:
        monkeypatch.setattr(mapper, "train_step", stuck_train_step)
        engine.call(IngestKeyframe(wall_keyframe(0, 0.3)), 10.0)
        assert entered.wait(10.0), "training never started"
        t0 = time.monotonic()
        with caplog.at_level(logging.WARNING, logger="ngm_service.core.thread_dump"):
            engine.stop()
        assert time.monotonic() - t0 < 3.0
        assert not engine.running
        lines = [r.getMessage() for r in caplog.records if "still busy" in r.getMessage()]
        assert len(lines) == 1 and "ngm-engine" in lines[0] and "stuck_train_step" in lines[0]
    finally:
        release.set()
        worker.join(10.0)
    assert not worker.is_alive()


def test_an_idle_engine_stops_at_once_without_a_warning(caplog) -> None:
    engine = MappingEngine(tiny_mapper(), EngineConfig(stop_timeout_s=5.0))
    engine.start()
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING):
        engine.stop()
    assert time.monotonic() - t0 < 2.0
    assert not [r for r in caplog.records if "still busy" in r.getMessage()]
