"""The scheduling that keeps one request from stalling the map, with stand-in mappers.

Mesh and render units get the worker for their first seconds of work (``engine.slow_burst_s``:
a client waits for them) and then share it with training (``engine.slow_share``), a slow query
is dropped between units once its deadline passed or its caller gave up, the cost bound refuses
a render before it is queued, and a big SDF query is answered in chunks with the small queries
that arrive meanwhile first (the real-service measurements are in tests/hardening/test_stall.py
and test_fairness.py).
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest

from ngm_service.core.errors import DeadlineExceeded, InvalidInput
from ngm_service.core.types import Intrinsics, RenderResult, SdfResult, StepReport
from ngm_service.engine import IngestKeyframe, MappingEngine, QuerySdf, RenderView
from ngm_service.engine.commands import ExtractMesh, Lanes
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.sdf_chunks import SdfChunks, chunked
from ngm_service.engine.slow_jobs import check_cost, covered_volume_m3, mesh_cells
from ngm_service.engine.worker import Worker
from tests.engine.test_scheduling import SchedulingFakeMapper, _kf

K = Intrinsics(100.0, 100.0, 15.5, 11.5, 32, 24)


class _TimedMapper(SchedulingFakeMapper):
    """Render tiles and training steps that take a set time (sleeps)."""

    def __init__(self, tile_s: float = 0.03, step_s: float = 0.01) -> None:
        super().__init__()
        self.tile_s, self.step_s = tile_s, step_s
        self.render_s = self.train_s = 0.0

    def render(self, T_W_C: np.ndarray, intrinsics: Intrinsics) -> RenderResult:
        t0 = time.perf_counter()
        time.sleep(self.tile_s)
        out = super().render(T_W_C, intrinsics)
        self.render_s += time.perf_counter() - t0
        return out

    def train_step(self) -> StepReport:
        t0 = time.perf_counter()
        time.sleep(self.step_s)
        out = super().train_step()
        self.train_s += time.perf_counter() - t0
        return out


def _worker(mapper: SchedulingFakeMapper, cfg: EngineConfig) -> tuple[Worker, Lanes]:
    lanes = Lanes(queue.Queue(), queue.Queue(), queue.Queue(), threading.Event())
    return Worker(mapper, lanes, cfg, iterations_per_frame=1), lanes


def _render_share(cfg: EngineConfig, rows: int) -> float:
    """Share of the worker a render of ``rows`` rows (8-row tiles of 30 ms) got while it ran,
    against training steps of 10 ms."""
    mapper = _TimedMapper(tile_s=0.03, step_s=0.01)
    worker, lanes = _worker(mapper, cfg)
    lanes.ingest.put(IngestKeyframe(_kf(0)))
    worker.turn()
    cmd = RenderView(np.eye(4), Intrinsics(100.0, 100.0, 15.5, 11.5, 32, rows))
    lanes.slow.put(cmd)
    mapper.train_s = 0.0
    for _ in range(2000):
        worker.turn()
        if cmd.future.done():
            break
    assert cmd.future.result(0).depth_m.shape == (rows, 32)
    assert mapper.train_s > 0, "training never stops for a render"
    return mapper.render_s / (mapper.render_s + mapper.train_s)


def test_stall_render_units_beyond_the_burst_get_their_share_of_the_worker() -> None:
    cfg = EngineConfig(query_grace_s=0.0, render_chunk_pixels=256, slow_burst_s=0.0)
    got = _render_share(cfg, 240)  # 30 tiles
    assert 0.23 < got <= 0.38, got  # engine.slow_share 0.33: training keeps two thirds


def test_stall_a_render_a_client_waits_for_gets_the_worker_for_its_burst() -> None:
    cfg = EngineConfig(query_grace_s=0.0, render_chunk_pixels=256, max_train_gap_s=0.1)
    got = _render_share(cfg, 240)  # 0.9 s of tiles, within the 5 s burst
    assert got >= 0.7, got  # training only every max_train_gap_s
    long = EngineConfig(query_grace_s=0.0, render_chunk_pixels=256, slow_burst_s=0.3)
    assert _render_share(long, 960) < 0.6, "after its burst a render shares the worker"


def test_stall_without_training_a_render_runs_at_full_speed() -> None:
    mapper = _TimedMapper(tile_s=0.001)
    worker, lanes = _worker(mapper, EngineConfig(render_chunk_pixels=256))
    cmd = RenderView(np.eye(4), K)  # no keyframe yet: nothing to train
    lanes.slow.put(cmd)
    for _ in range(3):
        worker.turn()
    assert cmd.future.result(0).depth_m.shape == (24, 32)
    assert mapper.calls == ["render8"] * 3


def test_stall_a_render_is_dropped_between_units_once_its_deadline_passed() -> None:
    mapper = _TimedMapper(tile_s=0.001)
    worker, lanes = _worker(mapper, EngineConfig(render_chunk_pixels=256))
    cmd = RenderView(np.eye(4), K, deadline_s=time.monotonic() + 0.2)
    lanes.slow.put(cmd)
    worker.turn()
    assert worker.slow_in_progress and mapper.calls == ["render8"]
    time.sleep(0.25)
    worker.turn()
    with pytest.raises(DeadlineExceeded, match="after 1 units of work"):
        cmd.future.result(0)
    assert not worker.slow_in_progress and mapper.calls == ["render8"]


def test_stall_a_caller_that_gave_up_is_not_worked_for() -> None:
    mapper = _TimedMapper(tile_s=0.05)
    engine = MappingEngine(mapper, EngineConfig(render_chunk_pixels=256), iterations_per_frame=1)
    engine.start()
    try:
        big = Intrinsics(100.0, 100.0, 15.5, 11.5, 32, 240)  # 30 tiles: 1.5 s
        with pytest.raises(DeadlineExceeded):
            engine.call(RenderView(np.eye(4), big), timeout_s=0.2)  # no deadline of its own
        time.sleep(0.2)
        tiles = len(mapper.calls)
        assert not engine.slow_in_progress and tiles <= 6
        time.sleep(0.2)
        assert len(mapper.calls) == tiles
    finally:
        engine.stop(5.0)


def test_stall_cost_bound_refuses_before_queueing() -> None:
    engine = MappingEngine(SchedulingFakeMapper(), EngineConfig(max_render_cost=700))
    engine.start()
    try:
        with pytest.raises(InvalidInput, match=r"intrinsics: a 32x24 render costs 768 pixel-s"):
            engine.submit(RenderView(np.eye(4), K))
        assert engine.depths().slow == 0
    finally:
        engine.stop(5.0)


def test_stall_mesh_cells_count_the_space_near_fields_within_the_bounds() -> None:
    one = (np.zeros((1, 3)), 1.0)  # a unit sphere: 4.19 m^3, cubes of 0.5 m that meet it
    alone = covered_volume_m3(one)
    assert 4.19 < alone <= 8.0  # the sphere, not its bounding box's neighbourhood
    assert mesh_cells(ExtractMesh(0.1), one) == pytest.approx(alone / 1e-3)
    far = ExtractMesh(0.1, ((-1e6, -1e6, -1e6), (1e6, 1e6, 1e6)))
    assert mesh_cells(far, one) == pytest.approx(alone / 1e-3)  # clipped to the map
    half = ExtractMesh(0.1, ((0.0, -5.0, -5.0), (9.0, 9.0, 9.0)))
    assert mesh_cells(half, one) == pytest.approx(alone / 2e-3)
    two = (np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]]), 1.0)  # far apart: not the box
    assert covered_volume_m3(two) == pytest.approx(2 * alone)
    assert mesh_cells(ExtractMesh(0.1), None) == 0.0
    cfg = EngineConfig(max_mesh_cells=5000)
    check_cost(None, half, cfg, one)
    with pytest.raises(InvalidInput, match=r"voxel_size_m, bounds: a 0.1 m mesh .* voxels"):
        check_cost(None, far, cfg, one)


class _SizedSdfMapper(SchedulingFakeMapper):
    """SDF = the point's x (so that chunk order shows), records each call's size; a call takes
    ``fixed_s`` + ``per_point_s`` per point."""

    def __init__(self, fixed_s: float = 0.0, per_point_s: float = 0.0) -> None:
        super().__init__()
        self.sizes: list[int] = []
        self.fixed_s, self.per_point_s = fixed_s, per_point_s

    def sdf(self, p_W, *, with_grad=False, with_color=False) -> SdfResult:
        self.sizes.append(len(p_W))
        time.sleep(self.fixed_s + self.per_point_s * len(p_W))
        grad = np.ones((len(p_W), 3), np.float32) if with_grad else None
        return SdfResult(p_W[:, 0].astype(np.float32), np.ones(len(p_W), bool), grad)


def test_fairness_big_query_in_chunks_is_the_whole_answer() -> None:
    p = np.zeros((10_000, 3), np.float32)
    p[:, 0] = np.arange(10_000)
    cmd = QuerySdf(p, with_grad=True)
    assert chunked(cmd, 16_384) and not chunked(QuerySdf(p), 16_384)
    assert cmd.future.set_running_or_notify_cancel()
    job, mapper = SdfChunks(cmd, unit_s=0.02, first_points=1024), _SizedSdfMapper()
    while not job.step(mapper):
        pass
    res = cmd.future.result(0)
    np.testing.assert_array_equal(res.sdf_m, p[:, 0])
    assert res.grad.shape == (10_000, 3) and len(mapper.sizes) > 1 and sum(mapper.sizes) == 10_000


def test_fairness_small_queries_go_before_the_next_chunk() -> None:
    mapper = _SizedSdfMapper(fixed_s=0.002, per_point_s=2e-6)
    engine = MappingEngine(mapper, EngineConfig(query_chunk_points=2048, query_bulk_share=1.0))
    engine.start()
    try:
        big = engine.submit(QuerySdf(np.zeros((200_000, 3), np.float32)))
        deadline = time.monotonic() + 5.0
        while engine.chunked_queries == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        t0 = time.monotonic()
        small = engine.call(QuerySdf(np.zeros((1000, 3), np.float32)), 2.0)
        waited_s = time.monotonic() - t0
        assert small.sdf_m.shape == (1000,) and not big.done()
        assert waited_s < 0.2, waited_s  # one chunk at most, not the whole big query
        assert big.result(30.0).sdf_m.shape == (200_000,)
        assert 1000 in mapper.sizes[1:-1]  # served between two chunks
    finally:
        engine.stop(5.0)


def test_fairness_a_big_query_is_dropped_once_its_deadline_passed() -> None:
    mapper = _SizedSdfMapper(fixed_s=0.002, per_point_s=2e-6)
    engine = MappingEngine(mapper, EngineConfig(query_chunk_points=2048))
    engine.start()
    try:
        cmd = QuerySdf(np.zeros((1_000_000, 3), np.float32), deadline_s=time.monotonic() + 0.3)
        with pytest.raises(DeadlineExceeded, match=r"after [\d,]+ of 1,000,000 points"):
            engine.submit(cmd).result(5.0)
        calls = len(mapper.sizes)
        time.sleep(0.2)
        assert len(mapper.sizes) == calls and engine.chunked_queries == 0
    finally:
        engine.stop(5.0)


class _StaleMapper(SchedulingFakeMapper):
    """A graph update left ``stale`` priors; each field's repair takes ``field_s``."""

    def __init__(self, stale: int, field_s: float = 0.005) -> None:
        super().__init__()
        self.stale, self.field_s, self.batches = stale, field_s, []

    @property
    def prior_stale(self) -> int:
        return self.stale

    def maintain_prior(self, max_fields: int = 1) -> int:
        n = min(max_fields, self.stale)
        time.sleep(n * self.field_s)
        self.stale -= n
        self.batches.append(n)
        return n


def test_the_repair_takes_bigger_batches_while_a_mesh_waits_for_it() -> None:
    cfg = EngineConfig(repair_unit_s=0.02, repair_unit_waited_s=0.1)
    mapper = _StaleMapper(stale=400)
    worker, lanes = _worker(mapper, cfg)
    for _ in range(6):  # nobody waits: batches of about 0.02 s (the estimate settles first)
        worker.turn()
    alone = mapper.batches[-1]
    lanes.slow.put(ExtractMesh(0.1))
    for _ in range(4):
        worker.turn()
    waited = mapper.batches[-1]
    assert 2 <= alone <= 8 and 12 <= waited <= 40, mapper.batches
    assert mapper.stale > 0 and lanes.slow.qsize() == 1  # the mesh starts once repaired
