"""Scheduling of the engine worker, with a recording stand-in for the mapper.

``SchedulingFakeMapper`` only records which call ran when; it does no mapping. These tests
check the order of work, deadlines, back-pressure and lockstep acks, not map results (the
integration tests in tests/transport and tests/client run the real Mapper).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from ngm_service.core.errors import DeadlineExceeded, NotReady, Overloaded
from ngm_service.core.types import (
    GraphUpdate,
    Intrinsics,
    Keyframe,
    MapStatus,
    RenderResult,
    SdfResult,
    StepReport,
)
from ngm_service.engine import (
    ApplyGraphUpdate,
    GetStatus,
    IngestKeyframe,
    MappingEngine,
    QuerySdf,
    RenderView,
    SetFramePose,
)
from ngm_service.engine.commands import Lanes
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.worker import Worker

K = Intrinsics(100.0, 100.0, 15.5, 11.5, 32, 24)


@dataclass
class _Result:
    keyframe_id: int = 0
    seq: int = 0
    duplicate: bool = False
    fields_added: tuple[int, ...] = ()
    fields_moved: tuple[int, ...] = ()


class SchedulingFakeMapper:
    """Records calls; ``gate`` (when set) makes train_step wait until it is released."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.map_version = 0
        self.seen: set[int] = set()
        self.gate: threading.Event | None = None

    def add_keyframe(self, kf: Keyframe) -> _Result:
        self.calls.append(f"kf{kf.keyframe_id}")
        dup = kf.keyframe_id in self.seen
        self.seen.add(kf.keyframe_id)
        self.map_version += 0 if dup else 1
        return _Result(keyframe_id=kf.keyframe_id, duplicate=dup)

    def apply_graph_update(self, upd: GraphUpdate) -> _Result:
        self.calls.append(f"graph{upd.seq}")
        return _Result(seq=upd.seq)

    def keyframe_ids(self) -> list[int]:
        return sorted(self.seen)

    def set_frame_pose(self, T_W_C: np.ndarray, timestamp_s: float) -> None:
        self.calls.append("frame")

    def train_step(self) -> StepReport:
        if self.gate is not None:
            self.gate.wait(5.0)
        self.calls.append("train")
        return StepReport(touched_field_ids=())

    def sdf(
        self, p_W: np.ndarray, *, with_grad: bool = False, with_color: bool = False
    ) -> SdfResult:
        self.calls.append("sdf")
        n = len(p_W)
        return SdfResult(np.zeros(n, np.float32), np.ones(n, bool))

    def mesh(self, voxel_size_m: float, bounds: object = None) -> object:
        self.calls.append("mesh")
        return None

    def render(self, T_W_C: np.ndarray, intrinsics: Intrinsics) -> RenderResult:
        self.calls.append(f"render{intrinsics.height}")
        h, w = intrinsics.height, intrinsics.width
        rows = np.arange(h, dtype=np.float32)[:, None] - intrinsics.cy + np.zeros((1, w))
        return RenderResult(rgb=np.zeros((h, w, 3), np.uint8), depth_m=rows.astype(np.float32))

    def status(self) -> MapStatus:
        return MapStatus(len(self.seen), 0, 0, self.map_version, None, 0.0, 0.0)

    def state_dict(self) -> dict:
        return {"seen": sorted(self.seen)}

    def load_state_dict(self, state: dict) -> None:
        self.seen = set(state["seen"])

    def reset(self) -> None:
        self.seen.clear()


def _kf(i: int) -> Keyframe:
    return Keyframe(
        i, 0.0, np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.float32), K, np.eye(4)
    )


def _worker(cfg: EngineConfig | None = None, iterations: int = 2):
    cfg = cfg or EngineConfig()
    lanes = Lanes(queue.Queue(), queue.Queue(), queue.Queue(), threading.Event())
    mapper = SchedulingFakeMapper()
    return Worker(mapper, lanes, cfg, iterations_per_frame=iterations), lanes, mapper


def test_queries_run_before_ingest_and_ingest_before_training() -> None:
    worker, lanes, mapper = _worker(EngineConfig(query_grace_s=0.0))
    lanes.ingest.put(IngestKeyframe(_kf(0)))
    worker.turn()
    assert mapper.calls == ["kf0"]
    lanes.ingest.put(IngestKeyframe(_kf(1)))
    lanes.fast.put(QuerySdf(np.zeros((3, 3), np.float32)))
    lanes.fast.put(GetStatus())
    worker.turn()
    worker.turn()
    assert mapper.calls == ["kf0", "sdf", "kf1", "train"]


def test_frame_poses_coalesce_to_the_newest() -> None:
    worker, lanes, mapper = _worker()
    first = SetFramePose(np.eye(4), 0.0)
    lanes.put_frame(first)
    lanes.put_frame(SetFramePose(np.eye(4), 1.0))
    assert first.future.result(0) is None
    worker.turn()
    worker.turn()
    assert mapper.calls == ["frame"]


def test_training_waits_briefly_after_a_query_but_not_for_ever() -> None:
    worker, lanes, mapper = _worker(EngineConfig(query_grace_s=10.0, max_train_gap_s=0.2))
    lanes.ingest.put(IngestKeyframe(_kf(0)))
    worker.turn()
    lanes.fast.put(QuerySdf(np.zeros((1, 3), np.float32)))
    worker.turn()  # serves the query, then holds training for the next query
    assert mapper.calls == ["kf0", "sdf"]
    time.sleep(0.25)
    worker.turn()  # the gap since the last step passed: train despite the grace
    assert mapper.calls == ["kf0", "sdf", "train"]


def test_expired_query_fails_with_deadline_exceeded() -> None:
    worker, lanes, _ = _worker()
    cmd = QuerySdf(np.zeros((1, 3), np.float32), deadline_s=time.monotonic() - 1)
    lanes.fast.put(cmd)
    worker.turn()
    with pytest.raises(DeadlineExceeded):
        cmd.future.result(0)


def test_render_runs_in_bands_with_queries_between() -> None:
    worker, lanes, mapper = _worker(EngineConfig(render_chunk_pixels=256))
    cmd = RenderView(np.eye(4), K)  # 32 x 24 pixels, 8 rows per band -> 3 bands
    lanes.slow.put(cmd)
    worker.turn()
    lanes.fast.put(QuerySdf(np.zeros((1, 3), np.float32)))
    worker.turn()
    worker.turn()
    res = cmd.future.result(0)
    assert mapper.calls == ["render8", "sdf", "render8", "render8"]
    assert res.depth_m.shape == (24, 32)
    # each band is rendered with its own principal point, so the rows line up again
    np.testing.assert_allclose(res.depth_m[:, 0], np.arange(24) - K.cy)


def test_lockstep_ack_waits_for_the_keyframes_training_steps() -> None:
    worker, lanes, mapper = _worker(EngineConfig(mode="lockstep"), iterations=2)
    cmd = IngestKeyframe(_kf(0))
    lanes.ingest.put(cmd)
    lanes.ingest.put(ApplyGraphUpdate(GraphUpdate(1, {0: np.eye(4)})))
    worker.turn()
    assert not cmd.future.done()
    worker.turn()
    assert not cmd.future.done()
    worker.turn()
    assert cmd.future.done()
    worker.turn()  # the graph update waited for the keyframe's steps
    worker.turn()  # nothing owed: lockstep does not train on its own
    assert mapper.calls == ["kf0", "train", "train", "graph1"]


def test_full_queue_answers_busy_and_in_flight_duplicates_share_a_future() -> None:
    mapper = SchedulingFakeMapper()
    mapper.gate = threading.Event()
    engine = MappingEngine(
        mapper, EngineConfig(ingest_queue_size=2, ack="applied"), iterations_per_frame=1
    )
    engine.start()
    try:
        first = engine.submit(IngestKeyframe(_kf(0)))
        first.result(2.0)  # the worker now trains, blocked on the gate
        a = engine.submit(IngestKeyframe(_kf(1)))
        assert engine.submit(IngestKeyframe(_kf(1))) is a
        engine.submit(IngestKeyframe(_kf(2)))
        with pytest.raises(Overloaded):
            engine.submit(IngestKeyframe(_kf(3)))
        mapper.gate.set()
        assert a.result(2.0).keyframe_id == 1
    finally:
        mapper.gate.set()
        engine.stop(5.0)
    with pytest.raises(NotReady):
        engine.submit(GetStatus())


def test_stop_writes_a_checkpoint_that_start_loads(tmp_path) -> None:
    mapper = SchedulingFakeMapper()
    engine = MappingEngine(mapper, EngineConfig(), data_dir=tmp_path)
    engine.start()
    engine.call(IngestKeyframe(_kf(4)), 2.0)
    engine.stop(5.0)
    again = SchedulingFakeMapper()
    assert MappingEngine(again, EngineConfig(), data_dir=tmp_path).recover() == 0
    assert again.seen == {4}


def test_accepted_ingest_is_logged_and_replayed_after_a_crash(tmp_path) -> None:
    mapper = SchedulingFakeMapper()
    mapper.gate = threading.Event()  # the worker blocks in its first training step
    engine = MappingEngine(mapper, EngineConfig(), data_dir=tmp_path)
    engine.start()
    try:
        assert not engine.call(IngestKeyframe(_kf(0)), 2.0).duplicate
        deadline = time.monotonic() + 5.0
        while mapper.calls != ["kf0"] and time.monotonic() < deadline:
            time.sleep(0.01)
        acks = [engine.call(IngestKeyframe(_kf(i)), 2.0) for i in (1, 2, 2)]
        assert [a.duplicate for a in acks] == [False, False, True]
        assert mapper.seen == {0}  # acknowledged, logged, not applied yet: now "crash"
        engine._journal.wal.close()
        again = SchedulingFakeMapper()
        assert MappingEngine(again, EngineConfig(), data_dir=tmp_path).recover() == 3
        assert again.seen == {0, 1, 2}
    finally:
        mapper.gate.set()
        engine.stop(5.0)
