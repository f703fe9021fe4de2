"""The engine end to end on CUDA: ingest, train, query, mesh, render, save and restore on both
devices; the training step's host syncs as CUDA counts them; growth's peak memory (needs CUDA,
run by ``benchmarks/gpu_check.sh``)."""

from __future__ import annotations

import importlib.util
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from ngm_service.engine import (
    ExtractMesh,
    GetStatus,
    IngestKeyframe,
    MappingEngine,
    QuerySdf,
    RenderView,
    SaveMap,
)
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.queries.config import QueryConfig
from ngm_service.training.config import TrainingConfig

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

_BOXROOM = Path(__file__).parents[1] / "training" / "boxroom.py"


def _boxroom():
    spec = importlib.util.spec_from_file_location("boxroom", _BOXROOM)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def keyframes():
    return _boxroom().render_keyframes(6)


def _mapper(device: str) -> Mapper:
    map_cfg = MapConfig(encoding=EncodingConfig(levels=8, log2_table_size=12, compile="off"))
    cfg = TrainingConfig(fields_per_step=8, rays_per_field=128)
    return Mapper(map_cfg, cfg, QueryConfig(mesh_min_iterations=0), device=device, seed=0)


def _probe_points(n: int = 1000) -> np.ndarray:
    """Points 10 cm inside the box room's walls (within the fields, which sit on surfaces)."""
    g = np.random.default_rng(0)
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.0, 2.5])  # boxroom.ROOM_MIN / MAX
    p = g.uniform(lo + 0.1, hi - 0.1, (n, 3))
    axis, side = g.integers(0, 3, n), g.integers(0, 2, n).astype(bool)
    p[np.arange(n), axis] = np.where(side, hi[axis] - 0.1, lo[axis] + 0.1)
    return p.astype(np.float32)


def test_engine_end_to_end_on_cuda_and_restore_on_both_devices(keyframes, tmp_path) -> None:
    mapper = _mapper("cuda")
    engine = MappingEngine(mapper, EngineConfig(), device="cuda", data_dir=tmp_path)
    engine.start()
    try:
        for kf in keyframes:
            assert not engine.call(IngestKeyframe(kf), 30.0).duplicate
        deadline = time.monotonic() + 60
        while engine.iterations < 60 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert engine.iterations >= 60, "training did not run on CUDA"
        pts = _probe_points()
        sdf = engine.call(QuerySdf(pts, with_grad=True, with_color=True), 30.0)
        assert np.isfinite(sdf.sdf_m).all() and sdf.observed.mean() > 0.5
        assert sdf.grad.shape == (1000, 3) and sdf.color.dtype == np.uint8
        mesh = engine.call(ExtractMesh(0.05), 120.0)
        assert len(mesh.faces) > 1000 and np.isfinite(mesh.vertices_W).all()
        kf = keyframes[0]
        view = engine.call(RenderView(kf.T_W_C, kf.intrinsics), 60.0)
        assert view.depth_m.shape == kf.depth_m.shape and np.isfinite(view.depth_m).all()
        assert view.rgb.shape == (*kf.depth_m.shape, 3)
        assert engine.call(GetStatus(), 10.0) is not None
        engine.call(SaveMap(), 60.0)
    finally:
        engine.stop(30.0)
    before = mapper.sdf(pts)
    for device in ("cuda", "cpu"):  # a map written on CUDA restores on either device
        again = _mapper(device)
        MappingEngine(again, EngineConfig(), device=device, data_dir=tmp_path).recover()
        assert again.keyframe_ids() == mapper.keyframe_ids()
        after = again.sdf(pts)
        np.testing.assert_array_equal(after.observed, before.observed)
        np.testing.assert_allclose(after.sdf_m, before.sdf_m, atol=2e-4)
        again.train_step()  # and trains on (the sampler reseeded across layouts)


def test_a_training_step_syncs_at_most_twice_as_cuda_counts(keyframes) -> None:
    mapper = _mapper("cuda")
    for kf in keyframes:
        mapper.add_keyframe(kf)
    mapper.train_step()  # builds the device tables
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            report = mapper.train_step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    syncs = [str(w.message) for w in caught if "synchroniz" in str(w.message)]
    assert report.touched_field_ids
    assert len(syncs) <= 2, "\n".join(syncs)


def test_the_keyframe_mirror_copies_only_new_rows(keyframes) -> None:
    mapper = _mapper("cuda")
    for kf in keyframes[:5]:
        mapper.add_keyframe(kf)
    mapper.train_step()
    mirror = mapper.trainer._keyframes
    copied = mirror.row_copies
    mapper.train_step()
    assert mirror.row_copies == copied  # nothing changed: nothing copied
    mapper.add_keyframe(keyframes[5])
    mapper.train_step()
    assert mirror.row_copies == copied + 1


def test_growth_needs_the_bank_plus_one_tensor_not_twice_the_bank() -> None:
    cfg = MapConfig(encoding=EncodingConfig(log2_table_size=14, compile="off"))
    bank = FieldBank(cfg, "cuda", seed=0)
    bank.add_fields(torch.rand(cfg.initial_capacity, 3), [0] * cfg.initial_capacity)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    start = torch.cuda.memory_allocated()
    bank.add_fields(torch.rand(1, 3), [0])  # full: grows by a quarter
    torch.cuda.synchronize()
    end, peak = torch.cuda.memory_allocated(), torch.cuda.max_memory_allocated()
    largest_new = bank.params["table"].numel() * bank.params["table"].element_size()
    assert bank.capacity > cfg.initial_capacity
    assert peak <= end + largest_new + 8 * 2**20, (start, end, peak, largest_new)
