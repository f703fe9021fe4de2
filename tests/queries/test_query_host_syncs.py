"""The GPU query path does not round-trip through the host (issue 17).

``HostSyncCounter`` counts, on CPU, the calls that would block on CUDA. With the numba kernels
off and the device-side neighbour search forced, the CPU runs the code the GPU runs; the pair
count is not read back (``blend.COUNT_PAIRS_ON`` as on a GPU). After a warm-up (index and
caches built once per map version), each chunk of an SDF query may read its answer back once.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.bench.sdf_speed import _observe_floor
from ngm_service.core.host_sync import HostSyncCounter
from ngm_service.core.types import Intrinsics, Keyframe
from ngm_service.map import prior as prior_grids
from ngm_service.map.config import EncodingConfig, MapConfig, PriorConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries import blend, sdf
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.sdf import query_sdf

CFG = QueryConfig(cpu_kernels=False, chunk_points=262_144)
ENCODING = EncodingConfig(levels=4, log2_table_size=8, compile="off")


@pytest.fixture(autouse=True)
def gpu_pair_policy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Pairs keep their fixed shape, as on a GPU (no count read back), and the prior is read
    by torch ops (on CPU a numba kernel reads it)."""
    monkeypatch.setattr(blend, "COUNT_PAIRS_ON", frozenset())
    monkeypatch.setattr(prior_grids, "KERNEL_ON", frozenset())


def _bank(prior: bool) -> FieldBank:
    cfg = MapConfig(encoding=ENCODING, prior=PriorConfig(enabled=prior))
    bank = FieldBank(cfg, "cpu", seed=3)
    rng = np.random.default_rng(2)
    ids = bank.add_fields(
        torch.as_tensor(rng.uniform(0, 3, (30, 3)), dtype=torch.float32), [0] * 30
    )
    if prior:  # a prior that saw nothing answers every point unobserved
        _observe_floor(bank, ids, 1.5)
    with torch.no_grad():  # outputs that differ between fields (the prior's residual is 0)
        bank.params["b2"][:30] += torch.randn(30, 4, generator=torch.Generator().manual_seed(0))
    return bank


def _points(n: int = 1000) -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.5, 3.5, (n, 3)).astype(np.float32)


def _syncs(fn) -> HostSyncCounter:
    fn()  # warm-up: index, device copies of the centres, alive count
    with HostSyncCounter() as counter:
        fn()
    return counter


@pytest.mark.parametrize("prior", [False, True])
@pytest.mark.parametrize(
    "kw", [{}, {"with_color": True}, {"with_grad": True}, {"with_grad": True, "with_color": True}]
)
def test_sdf_query_reads_back_once_per_chunk(prior: bool, kw: dict) -> None:
    bank = _bank(prior)
    index = FieldIndex(bank, kernels=False, device_search=True)
    p = _points()
    counter = _syncs(lambda: query_sdf(bank, index, p, CFG, **kw))
    assert counter.count <= 1, counter.report()
    assert not sdf._NO_POSITION_GRAD.get(bank, False)  # the gradient was autograd's


def test_each_chunk_reads_back_once() -> None:
    bank = _bank(prior=True)
    index = FieldIndex(bank, kernels=False, device_search=True)
    cfg = CFG.model_copy(update={"chunk_points": 1024})
    counter = _syncs(lambda: query_sdf(bank, index, _points(3000), cfg, with_color=True))
    assert counter.count <= 3, counter.report()


@pytest.mark.parametrize("prior", [False, True])
def test_device_path_matches_the_host_path(prior: bool, monkeypatch) -> None:
    """Device search + padded pairs give the kd-tree + counted pairs' answer."""
    bank = _bank(prior)
    p = _points(2000)
    device = query_sdf(
        bank, FieldIndex(bank, kernels=False, device_search=True), p, CFG, with_grad=True,
        with_color=True,
    )  # fmt: skip
    monkeypatch.setattr(blend, "COUNT_PAIRS_ON", frozenset({"cpu"}))
    host = query_sdf(
        bank, FieldIndex(bank, kernels=False, device_search=False), p, CFG, with_grad=True,
        with_color=True,
    )  # fmt: skip
    assert 0.2 < device.observed.mean() < 1.0  # both inside and outside points
    np.testing.assert_array_equal(device.observed, host.observed)
    np.testing.assert_allclose(device.sdf_m, host.sdf_m, atol=1e-6)
    np.testing.assert_allclose(device.grad, host.grad, atol=1e-4)
    assert np.abs(device.color.astype(int) - host.color).max() <= 1


def test_mapper_sdf_reads_back_once() -> None:
    from ngm_service.engine.mapper import Mapper
    from ngm_service.training.config import TrainingConfig

    map_cfg = MapConfig(encoding=ENCODING)
    train_cfg = TrainingConfig(fields_per_step=2, rays_per_field=16)
    mapper = Mapper(map_cfg, train_cfg, CFG, device="cpu", seed=0)
    K = Intrinsics(16.0, 16.0, 15.5, 11.5, 32, 24)
    rgb = np.full((24, 32, 3), 120, np.uint8)
    depth = np.full((24, 32), 1.5, np.float32)
    mapper.add_keyframe(Keyframe(1, 0.0, rgb, depth, K, np.eye(4)))
    mapper.index.device_search = True
    # points around the wall at 1.5 m in front of the camera
    p = np.random.default_rng(1).uniform((-1, -1, 0.5), (1, 1, 2.5), (1000, 3)).astype(np.float32)
    for kw in ({}, {"with_grad": True, "with_color": True}):
        counter = _syncs(lambda kw=kw: mapper.sdf(p, **kw))
        assert counter.count <= 1, counter.report()
    assert mapper.sdf(p).observed.any()


@pytest.mark.parametrize("voxel_m", [0.05, 0.02])  # fine samples only; coarse pass first
def test_mesh_batch_reads_each_sdf_grid_back_once(voxel_m: float, monkeypatch) -> None:
    """A batch of blocks: one read per SDF evaluation (coarse pass, fine samples) and one
    for the colours of its vertices; marching cubes runs on the host."""
    from qstandin import AnalyticBank, grid_centers

    from ngm_service.queries import mesh
    from ngm_service.queries.mesh import extract_mesh_steps

    monkeypatch.setattr(FieldIndex, "searches_on_device", lambda self: True)
    bank = AnalyticBank(grid_centers((-1, -1, -1), (1, 1, 1), 1.0) + 0.05, sphere=((0, 0, 0), 0.7))
    cfg = QueryConfig(cpu_kernels=False, mesh_min_iterations=0, mesh_blocks_per_step=4)
    grid = mesh.mb.make_grid(voxel_m, cfg.mesh_block_cells, cfg.mesh_coarse_factor, 0.1, 1.25)
    evaluations = 2 if grid.factor > 1 else 1
    steps = extract_mesh_steps(bank, cfg, voxel_size_m=voxel_m, unit_s=10.0)
    batches, faces = _count_batches(steps, evaluations + 1)
    assert batches >= 2 and faces > 0


def _count_batches(steps, budget: int) -> tuple[int, int]:
    """Run a mesh generator past its set-up; every block batch must make at most ``budget``
    counted syncs, all of them ``read_back``. Returns (batches, faces)."""
    next(steps)  # set-up: the candidate blocks and the mesh's own field index
    batches = 0
    while True:
        with HostSyncCounter() as counter:
            try:
                next(steps)
            except StopIteration as done:
                return batches, len(done.value.faces)
        batches += 1
        assert counter.count <= budget, counter.report()
        assert all(e.where.endswith("read_back") for e in counter.events), counter.report()


@pytest.mark.parametrize("voxel_m", [0.05, 0.02])  # fine samples only; coarse pass first
def test_prior_first_mesh_batch_reads_each_grid_back_once(voxel_m: float, monkeypatch) -> None:
    """The default meshing (prior on, ``mesh_prior_first``) on the torch path: the prior's SDF
    grids (coarse pass, fine samples) come back once each; the vertex colours, the Newton
    step onto prior + network (the prior's gradient by six probes, blended on the device)
    and the seen mask share one read. Before: 9 counted syncs per warm batch at 5 cm (the
    grid's and the colours' reads, then the vertices, the probes' s and the blended s and
    observed mask copied to the host for a Newton step in numpy)."""
    from ngm_service.queries import mesh
    from ngm_service.queries.mesh import extract_mesh, extract_mesh_steps

    monkeypatch.setattr(FieldIndex, "searches_on_device", lambda self: True)
    bank = _bank(prior=True)
    cfg = QueryConfig(cpu_kernels=False, mesh_min_iterations=0, mesh_blocks_per_step=4)
    assert cfg.mesh_prior_first
    grid = mesh.mb.make_grid(voxel_m, cfg.mesh_block_cells, cfg.mesh_coarse_factor, 0.1, 1.25)
    evaluations = 2 if grid.factor > 1 else 1
    extract_mesh(bank, None, cfg, voxel_size_m=voxel_m)  # warm-up: the alive count is cached
    steps = extract_mesh_steps(bank, cfg, voxel_size_m=voxel_m, unit_s=10.0)
    batches, faces = _count_batches(steps, evaluations + 1)
    assert batches >= 2 and faces > 0
    # the Newton step ran: the network's residual moves vertices off the prior's floor
    z = extract_mesh(bank, None, cfg, voxel_size_m=voxel_m).vertices_W[:, 2]
    assert np.quantile(np.abs(z - 1.5), 0.9) > 1e-3


def _room_views(k: int) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int], torch.Tensor]:
    """Poses, intrinsics, image size and depth of ``k`` keyframes of the box room."""
    from qboxroom import render_keyframes

    kfs = render_keyframes(k, 40, 30)
    T = torch.from_numpy(np.stack([f.T_W_C for f in kfs])).float()
    K = kfs[0].intrinsics
    intr = torch.tensor([[K.fx, K.fy, K.cx, K.cy]] * k)
    depth = torch.from_numpy(np.stack([f.depth_m for f in kfs])).float()
    return T, intr, (K.height, K.width), depth


def test_seen_mask_on_the_device_path_is_sync_free(monkeypatch) -> None:
    """Every pass tests every point (no nonzero or boolean index) and answers as the CPU's
    compacting passes do; two passes of keyframes."""
    from ngm_service.queries import visibility

    T, intr, hw, depth = _room_views(20)
    p = torch.rand(5000, 3, generator=torch.Generator().manual_seed(0)) * 4.0 - 0.5
    lookup = lambda k, v, u: depth[k, v, u]  # noqa: E731 - tables on the points' device
    want = visibility.seen_mask(p, T, intr, hw, lookup, 0.05)
    monkeypatch.setattr(visibility, "COMPACT_ON", frozenset())
    with HostSyncCounter() as counter:
        got = visibility.seen_mask(p, T, intr, hw, lookup, 0.05)
    assert counter.count == 0, counter.report()
    assert torch.equal(got, want) and 0 < int(want.sum()) < len(p)


def test_culled_mesh_batch_reads_each_grid_back_once(monkeypatch) -> None:
    """Without the prior and with ``mesh_cull_unseen``: the seen mask of the coarse samples is
    applied on the device and that of the vertices rides with their colours."""
    from qstandin import AnalyticBank, grid_centers

    from ngm_service.queries import visibility
    from ngm_service.queries.mesh import extract_mesh_steps

    monkeypatch.setattr(FieldIndex, "searches_on_device", lambda self: True)
    monkeypatch.setattr(visibility, "COMPACT_ON", frozenset())
    T, intr, hw, depth = _room_views(4)
    centre = ((1.5, 1.2, 1.0), 0.7)
    bank = AnalyticBank(grid_centers((0.5, 0.2, 0.0), (2.5, 2.2, 2.0), 1.0) + 0.05, sphere=centre)

    def seen_fn(p_W: torch.Tensor, margin_m: float) -> torch.Tensor:
        return visibility.seen_mask(p_W, T, intr, hw, lambda k, v, u: depth[k, v, u], margin_m)

    cfg = QueryConfig(cpu_kernels=False, mesh_min_iterations=0, mesh_blocks_per_step=4)
    steps = extract_mesh_steps(bank, cfg, voxel_size_m=0.02, unit_s=10.0, seen_fn=seen_fn)
    batches, faces = _count_batches(steps, 2 + 1)  # coarse pass, fine samples, colours
    assert batches >= 2 and faces > 0
