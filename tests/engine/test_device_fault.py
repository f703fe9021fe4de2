"""A fault of the accelerator stops the engine at once, loudly, and loses nothing acked.

The fault is injected where CUDA would raise it (the training step, or a query) on the real
mapper; the classification of errors is checked on the exception types torch raises.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
import torch
from tiny_map import tiny_mapper, wall_keyframe

from ngm_service.core.device import is_device_fault
from ngm_service.core.errors import NotReady
from ngm_service.engine import GetStatus, IngestKeyframe, MappingEngine, QuerySdf
from ngm_service.engine.config import EngineConfig

ILLEGAL_ACCESS = "CUDA error: an illegal memory access was encountered"


@pytest.mark.parametrize(
    ("exc", "fault"),
    [
        (torch.AcceleratorError(ILLEGAL_ACCESS), True),
        (RuntimeError("CUDA error: device-side assert triggered"), True),
        (RuntimeError("CUBLAS_STATUS_EXECUTION_FAILED when calling cublasSgemm"), True),
        (torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"), False),
        (RuntimeError("shape '[2, 3]' is invalid for input of size 5"), False),
        (ValueError("CUDA error in a message of another kind"), False),
    ],
)
def test_what_counts_as_a_device_fault(exc, fault) -> None:
    assert is_device_fault(exc) is fault


def _wait(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


def test_a_device_fault_in_training_stops_the_engine_and_the_log_keeps_every_ack(
    tmp_path, monkeypatch, caplog
) -> None:
    mapper = tiny_mapper()
    engine = MappingEngine(mapper, EngineConfig(), data_dir=tmp_path)
    engine.start()
    stopped = []
    engine.faults.add_listener(stopped.append)
    try:
        for i in range(3):
            assert not engine.call(IngestKeyframe(wall_keyframe(i, 0.3)), 10.0).duplicate

        def broken_step():
            raise torch.AcceleratorError(ILLEGAL_ACCESS)

        with caplog.at_level(logging.CRITICAL, logger="ngm_service.engine.device_fault"):
            monkeypatch.setattr(mapper, "train_step", broken_step)
            assert _wait(lambda: engine.faults.tripped)
            assert _wait(lambda: not engine.running)
        assert len(stopped) == 1 and isinstance(stopped[0], torch.AcceleratorError)
        lines = [r.getMessage() for r in caplog.records if r.levelno == logging.CRITICAL]
        assert len(lines) == 1 and "device fault" in lines[0] and ILLEGAL_ACCESS in lines[0]
        with pytest.raises(NotReady):
            engine.submit(GetStatus())
    finally:
        engine.stop(5.0)
    assert not list((tmp_path / "checkpoints").glob("*")), "no checkpoint from a broken device"
    again = tiny_mapper()
    assert MappingEngine(again, EngineConfig(), data_dir=tmp_path).recover() == 3
    assert again.keyframe_ids() == [0, 1, 2]


def test_a_device_fault_in_a_query_fails_it_and_stops_the_engine(monkeypatch) -> None:
    mapper = tiny_mapper()
    engine = MappingEngine(mapper, EngineConfig(mode="lockstep"), iterations_per_frame=1)
    engine.start()
    try:
        engine.call(IngestKeyframe(wall_keyframe(0, 0.3)), 10.0)

        def broken_sdf(*_, **__):
            raise RuntimeError("CUDA error: device-side assert triggered")

        monkeypatch.setattr(mapper, "sdf", broken_sdf)
        fut = engine.submit(QuerySdf(np.zeros((4, 3), np.float32), deadline_s=time.monotonic() + 5))
        with pytest.raises(RuntimeError, match="device-side assert"):
            fut.result(5.0)
        assert _wait(lambda: not engine.running)
        assert engine.faults.tripped
    finally:
        engine.stop(5.0)
