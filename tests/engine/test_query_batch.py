"""SDF queries waiting together: one evaluation, the same answers as one by one."""

from __future__ import annotations

import queue
import threading
import time

import numpy as np

from ngm_service.core.errors import InvalidInput
from ngm_service.engine import GetStatus, MappingEngine, QuerySdf
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.mapper import Mapper
from ngm_service.engine.query_batch import take_batch
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.training.config import TrainingConfig
from tests.engine.test_mapper import _wall_keyframe


def _sdf(n: int, seed: int, **kw: bool) -> QuerySdf:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-1.0, -1.0, 0.5], [1.0, 1.0, 2.0], (n, 3)).astype(np.float32)
    return QuerySdf(pts, deadline_s=time.monotonic() + 10.0, **kw)


def test_take_batch_joins_sdf_queries_and_keeps_the_others_in_order() -> None:
    lane: queue.Queue = queue.Queue()
    status, grad = GetStatus(), _sdf(5, 2, with_grad=True)
    a, b, big = _sdf(40, 3), _sdf(50, 4, with_color=True), _sdf(500, 5)
    bad = QuerySdf(np.zeros(4, np.float32))  # not [N, 3]: runs alone (and fails alone)
    for cmd in (status, a, grad, bad, b, big):
        lane.put(cmd)
    first = _sdf(10, 1)
    batch, others, carry = take_batch(first, lane, max_points=200)
    assert batch == [first, a, b]
    assert others == [status, grad, bad, big]  # big never fits the budget
    assert carry is None and lane.empty()
    assert take_batch(first, lane, max_points=0) == ([first], [], None)
    assert take_batch(grad, lane, max_points=200) == ([grad], [], None)


def test_take_batch_carries_the_query_that_overflows_the_budget() -> None:
    lane: queue.Queue = queue.Queue()
    a, b, c = _sdf(60, 1), _sdf(60, 2), _sdf(60, 3)
    for cmd in (a, b, c):
        lane.put(cmd)
    first = _sdf(60, 0)
    batch, others, carry = take_batch(first, lane, max_points=150)
    assert batch == [first, a] and others == [] and carry is b
    assert list(lane.queue) == [c]  # left for the next batch, which starts with ``carry``


POISON_M = 99.0


class _GatedMapper(Mapper):
    """A real mapper whose first SDF evaluation waits for ``gate`` (queries queue meanwhile)."""

    def __init__(self) -> None:
        map_cfg = MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"))
        train_cfg = TrainingConfig(fields_per_step=2, rays_per_field=16)
        super().__init__(map_cfg, train_cfg, QueryConfig(), device="cpu", seed=0)
        self.gate = threading.Event()
        self.entered = threading.Event()
        self.sizes: list[int] = []

    def sdf(self, p_W, **kw):
        self.sizes.append(len(p_W))
        if len(self.sizes) == 1:
            self.entered.set()
            self.gate.wait(10.0)
        if (np.asarray(p_W) == POISON_M).any():  # stands for any evaluation failure
            raise InvalidInput("points: poisoned")
        return super().sdf(p_W, **kw)


def _run_queued(cmds: list[QuerySdf]) -> tuple[_GatedMapper, list]:
    """Submit ``cmds`` while the engine's first evaluation is held; their results or errors."""
    mapper = _GatedMapper()
    mapper.add_keyframe(_wall_keyframe(0))
    engine = MappingEngine(mapper, EngineConfig(mode="lockstep", query_batch_points=1000))
    engine.start()
    try:
        blocker = engine.submit(_sdf(10, 0))
        assert mapper.entered.wait(5.0)
        futures = [engine.submit(c) for c in cmds]
        mapper.gate.set()
        blocker.result(10.0)
        outcomes = [f.exception(10.0) or f.result() for f in futures]
    finally:
        mapper.gate.set()
        engine.stop(5.0)
    return mapper, outcomes


def test_waiting_queries_share_one_evaluation_with_identical_answers() -> None:
    cmds = [_sdf(50, 1), _sdf(60, 2, with_color=True), _sdf(5, 3, with_grad=True), _sdf(70, 4)]
    mapper, results = _run_queued(cmds)
    assert mapper.sizes == [10, 180, 5]  # the three without gradient in one evaluation
    for cmd, got in zip(cmds, results, strict=True):
        alone = Mapper.sdf(mapper, cmd.p_W, with_grad=cmd.with_grad, with_color=cmd.with_color)
        np.testing.assert_allclose(got.sdf_m, alone.sdf_m, atol=1e-6)
        np.testing.assert_array_equal(got.observed, alone.observed)
        assert (got.color is None) == (not cmd.with_color)
        assert (got.grad is None) == (not cmd.with_grad)
        if cmd.with_color:
            assert np.abs(got.color.astype(int) - alone.color.astype(int)).max() <= 1
    assert results[0].observed.any()  # the points lie in the wall's fields


def test_a_failing_query_fails_alone() -> None:
    poisoned = _sdf(20, 1)
    poisoned.p_W[3] = POISON_M
    mapper, outcomes = _run_queued([_sdf(30, 2), poisoned, _sdf(40, 3)])
    assert outcomes[0].sdf_m.shape == (30,) and outcomes[2].sdf_m.shape == (40,)
    assert isinstance(outcomes[1], InvalidInput) and "poisoned" in str(outcomes[1])
    assert mapper.sizes == [10, 90, 30, 20, 40]  # the batch failed, then one by one
