"""Graph updates naming keyframes the map never received: refused at submit with
UnknownKeyframe (NOT_FOUND on the wire) before the log; queued keyframes count as known."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from tiny_map import tiny_mapper, wall_keyframe

from ngm_service.core.errors import UnknownKeyframe
from ngm_service.core.types import GraphUpdate
from ngm_service.engine import ApplyGraphUpdate, GetStatus, IngestKeyframe, MappingEngine
from ngm_service.engine.config import EngineConfig


def _wal_bytes(data_dir: Path) -> bytes:
    return b"".join(p.read_bytes() for p in sorted((data_dir / "wal").glob("*.log")))


@pytest.mark.parametrize("ack", ["applied", "accepted"])
def test_queued_keyframes_are_known_unknown_ones_refused(tmp_path: Path, ack: str) -> None:
    mapper = tiny_mapper()
    engine = MappingEngine(mapper, EngineConfig(ack=ack), data_dir=tmp_path)
    engine.start()
    try:
        engine.call(IngestKeyframe(wall_keyframe(0)), 30.0)
        with engine._worker.map_lock.write():  # the worker cannot apply anything meanwhile
            queued = engine.submit(IngestKeyframe(wall_keyframe(1)))
            moved = np.eye(4)
            moved[1, 3] = 0.2
            upd = engine.submit(ApplyGraphUpdate(GraphUpdate(3, {0: moved, 1: moved})))
            wal = _wal_bytes(tmp_path)
            with pytest.raises(UnknownKeyframe, match="poses: keyframes 7, 8 were never"):
                engine.submit(ApplyGraphUpdate(GraphUpdate(4, {0: moved, 8: moved, 7: moved})))
            with pytest.raises(UnknownKeyframe, match="removed: keyframes 9 "):
                engine.submit(ApplyGraphUpdate(GraphUpdate(4, {}, removed=(9,))))
            assert _wal_bytes(tmp_path) == wal  # refused before the log
        queued.result(30.0)
        upd.result(30.0)
        later = engine.call(ApplyGraphUpdate(GraphUpdate(4, {1: np.eye(4)})), 30.0)
        assert not later.duplicate  # the refused seq was not consumed
        deadline = time.monotonic() + 30.0  # accepted acks come before the worker applies
        while engine.call(GetStatus(), 10.0).map.last_graph_seq != 4:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        np.testing.assert_allclose(mapper.store.pose(0), moved)
    finally:
        engine.stop(10.0)


def test_recovered_keyframes_are_known(tmp_path: Path) -> None:
    engine = MappingEngine(tiny_mapper(), EngineConfig(ack="applied"), data_dir=tmp_path)
    engine.start()
    engine.call(IngestKeyframe(wall_keyframe(5)), 30.0)
    engine.stop(10.0)  # checkpoint: keyframe 5 is in it, not in the log tail
    again = MappingEngine(tiny_mapper(), EngineConfig(ack="applied"), data_dir=tmp_path)
    assert again.recover() == 0
    again.start()
    try:
        assert not again.call(ApplyGraphUpdate(GraphUpdate(1, {5: np.eye(4)})), 30.0).duplicate
        with pytest.raises(UnknownKeyframe):
            again.submit(ApplyGraphUpdate(GraphUpdate(2, {6: np.eye(4)})))
    finally:
        again.stop(10.0)
