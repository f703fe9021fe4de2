"""The training step of the GPU path makes at most 2 host round trips (issue 17).

Counted on CPU with :class:`HostSyncCounter`: every call that would block the host on CUDA
(read-backs, data-dependent shapes, synchronous uploads), through the mapper as the worker
calls it. The step's one read-back is its report (losses and touched fields).
"""

from __future__ import annotations

import numpy as np
import pytest
from boxroom import render_keyframes

from ngm_service.core.host_sync import HostSyncCounter
from ngm_service.core.types import GraphUpdate
from ngm_service.engine.mapper import Mapper
from ngm_service.map import prior
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.storage.config import StorageConfig
from ngm_service.training import optim
from ngm_service.training.config import TrainingConfig

MAX_SYNCS_PER_STEP = 2


@pytest.fixture(autouse=True)
def gpu_row_policy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Count the device path: the optimizer updates every row, as on a GPU (on CPU it picks
    the valid rows out, ``optim.PICK_ROWS_ON``)."""
    monkeypatch.setattr(optim, "PICK_ROWS_ON", frozenset())
    monkeypatch.setattr(prior, "KERNEL_ON", frozenset())  # and reads the prior in torch


@pytest.fixture(scope="module")
def keyframes():
    return render_keyframes(6)


def _mapper(keyframes, storage: StorageConfig | None = None) -> Mapper:
    map_cfg = MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=10, compile="off"))
    cfg = TrainingConfig(fields_per_step=4, rays_per_field=64)
    mapper = Mapper(map_cfg, cfg, QueryConfig(cpu_kernels=False), storage, device="cpu")
    for kf in keyframes:
        mapper.add_keyframe(kf)
    return mapper


def _counted_step(mapper: Mapper):
    with HostSyncCounter() as counter:
        report = mapper.train_step()
    return counter, report


@pytest.mark.parametrize("capped", [False, True], ids=["uncapped", "ram-capped"])
def test_a_training_step_makes_at_most_two_host_syncs(keyframes, capped) -> None:
    storage = StorageConfig(keyframe_ram_mb=64 if capped else None)
    mapper = _mapper(keyframes, storage)
    mapper.train_step()  # the first step after a change builds the device tables
    for _ in range(3):
        counter, report = _counted_step(mapper)
        assert report.touched_field_ids, "the step trained nothing"
        assert counter.count <= MAX_SYNCS_PER_STEP, counter.report()


def test_only_a_change_costs_more_and_the_next_step_is_back_to_the_budget(keyframes) -> None:
    mapper = _mapper(keyframes)
    mapper.train_step()
    T = mapper.store.pose(keyframes[0].keyframe_id).copy()
    T[0, 3] += 0.01
    mapper.apply_graph_update(GraphUpdate(seq=1, poses_W_C={keyframes[0].keyframe_id: T}))
    after_change, _ = _counted_step(mapper)
    steady, _ = _counted_step(mapper)
    assert after_change.count > MAX_SYNCS_PER_STEP  # the tables were rebuilt (a real change)
    assert steady.count <= MAX_SYNCS_PER_STEP, steady.report()
    moved = mapper.trainer._keyframes.tables(mapper.store).T_W_K
    np.testing.assert_allclose(moved[0, 0, 3].item(), T[0, 3], atol=1e-6)


def test_the_counter_sees_what_would_block() -> None:
    """The instrument itself: each kind of blocking call counts, device-resident maths not."""
    import torch

    x = torch.arange(6.0)
    with HostSyncCounter() as c:
        y = (x * 2).sum() + torch.topk(x, 2).values.sum()  # device-resident: no sync
    assert c.count == 0, c.report()
    with HostSyncCounter() as c:
        y.item()
        x.tolist()
        bool(x.any())
        x[x > 2]
        torch.nonzero(x)
        x.to("cpu")
        torch.tensor([1.0], device="cpu")
        x.to("cpu", non_blocking=True)  # asynchronous: not counted
        torch.from_numpy(np.zeros(2))  # a host view: not counted
    reasons = [e.reason for e in c.events]
    assert reasons == [
        "item()",
        "tolist()",
        "bool(tensor)",
        "boolean-mask index",
        "nonzero",
        "to(device)",
        "torch.tensor(host data, device=)",
    ], c.report()
    assert all("test_host_syncs.py" in e.where for e in c.events)
