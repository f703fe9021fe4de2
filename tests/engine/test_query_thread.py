"""Queries on their own thread: answered during a training step, ordered against writes."""

from __future__ import annotations

import threading
import time

import numpy as np

from ngm_service.engine import GetStatus, IngestKeyframe, MappingEngine, QuerySdf
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.map_lock import MapLock
from tests.engine.test_scheduling import SchedulingFakeMapper, _kf


def _sdf_cmd() -> QuerySdf:
    return QuerySdf(np.zeros((10, 3), np.float32), deadline_s=time.monotonic() + 5.0)


class _SlowStepMapper(SchedulingFakeMapper):
    """A training step that blocks on ``gate`` and says when it started."""

    def __init__(self) -> None:
        super().__init__()
        self.gate = threading.Event()
        self.in_step = threading.Event()

    def train_step(self):
        self.in_step.set()
        return super().train_step()


def test_query_is_answered_while_a_training_step_runs() -> None:
    mapper = _SlowStepMapper()
    engine = MappingEngine(mapper, EngineConfig(ack="applied"), iterations_per_frame=1)
    engine.start()
    try:
        engine.call(IngestKeyframe(_kf(0)), 2.0)
        assert mapper.in_step.wait(2.0)  # the worker is inside a step that does not end
        t0 = time.perf_counter()
        out = engine.call(_sdf_cmd(), 2.0)
        waited_s = time.perf_counter() - t0
        assert out.sdf_m.shape == (10,)
        assert waited_s < 0.5, waited_s  # the step is still blocked on the gate
        assert "train" not in mapper.calls
        assert engine.call(GetStatus(), 2.0).map.keyframes == 1
    finally:
        mapper.gate.set()
        engine.stop(5.0)


def test_without_the_query_thread_the_worker_serves_queries_between_steps() -> None:
    mapper = SchedulingFakeMapper()
    engine = MappingEngine(mapper, EngineConfig(query_thread=False), iterations_per_frame=1)
    engine.start()
    try:
        assert engine.call(_sdf_cmd(), 2.0).sdf_m.shape == (10,)
    finally:
        engine.stop(5.0)


def test_waiting_query_goes_before_a_waiting_writer() -> None:
    lock = MapLock(max_writer_wait_s=5.0)
    order: list[str] = []
    entered = threading.Event()

    def writer() -> None:
        with lock.write():
            order.append("write")

    def query() -> None:
        entered.set()
        with lock.query():
            order.append("query")

    with lock.write():  # held: both wait
        w = threading.Thread(target=writer)
        w.start()
        time.sleep(0.05)
        q = threading.Thread(target=query)
        q.start()
        entered.wait(1.0)
        time.sleep(0.05)
    w.join(2.0)
    q.join(2.0)
    assert order == ["query", "write"]


def test_a_stream_of_queries_cannot_starve_a_writer() -> None:
    lock = MapLock(max_writer_wait_s=0.05)
    stop = threading.Event()

    def stream() -> None:
        while not stop.is_set():
            with lock.query():
                time.sleep(0.002)

    threads = [threading.Thread(target=stream) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        time.sleep(0.05)
        waits = []
        for _ in range(5):
            t0 = time.perf_counter()
            with lock.write():
                waits.append(time.perf_counter() - t0)
    finally:
        stop.set()
        for t in threads:
            t.join(2.0)
    assert max(waits) < 0.5, waits
