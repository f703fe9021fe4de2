"""The numba CPU query kernels agree with the torch path, and fall back where they do not apply."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from ngm_service.map import cpu_kernel_build, cpu_kernels
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.blend import blend
from ngm_service.queries.config import QueryConfig
from tests.map.test_pair_inference import make_bank

pytest.importorskip("numba")


@pytest.fixture(scope="module", autouse=True)
def compiled() -> None:
    assert cpu_kernels.prepare() is not None, "the kernels did not compile (see the log)"


def query_points(bank, n: int, seed: int = 0) -> torch.Tensor:
    """Points in and around the fields, some outside every field."""
    g = torch.Generator().manual_seed(seed)
    lo = bank.centers_W().min(0).values - 1.5
    hi = bank.centers_W().max(0).values + 1.5
    return lo + torch.rand(n, 3, generator=g) * (hi - lo)


def both_paths(bank, p_W: torch.Tensor, cfg: QueryConfig):
    off = cfg.model_copy(update={"cpu_kernels": False})
    torch_out = blend(bank, FieldIndex(bank, kernels=False), p_W, off, with_color=True)
    kernel_out = blend(bank, FieldIndex(bank), p_W, cfg, with_color=True)
    return torch_out, kernel_out


@pytest.mark.parametrize(("knn", "levels"), [(1, 12), (2, 12), (3, 12), (2, 16)])
def test_blend_kernel_equals_torch_path(knn: int, levels: int) -> None:
    bank = make_bank("permutohedral", levels=levels)
    cfg = QueryConfig(knn=knn)
    p_W = query_points(bank, 3000)
    ref, got = both_paths(bank, p_W, cfg)
    assert torch.equal(got.observed, ref.observed)
    assert 0 < int(ref.observed.sum()) < p_W.shape[0]  # points inside and outside fields
    torch.testing.assert_close(got.s, ref.s, atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(got.rgb, ref.rgb, atol=2e-6, rtol=1e-5)
    assert torch.all(got.s[~got.observed] == 1.0)


def test_blend_kernel_is_used_for_small_queries() -> None:
    """The kernel answers (no torch pair inference) for a small query."""
    bank = make_bank("permutohedral", levels=12)
    p_W = query_points(bank, 500, seed=2)
    calls = []
    original = bank.infer_pairs
    bank.infer_pairs = lambda *a, **k: calls.append(1) or original(*a, **k)
    blend(bank, FieldIndex(bank), p_W, QueryConfig())
    assert calls == []
    blend(bank, FieldIndex(bank, kernels=False), p_W, QueryConfig(cpu_kernels=False))
    assert calls == [1]


def test_large_chunks_and_other_encodings_use_torch_path() -> None:
    bank = make_bank("permutohedral", levels=12)
    many = query_points(bank, cpu_kernels.MAX_POINTS + 1, seed=3).numpy()
    ids, dist = FieldIndex(bank).knn(many, 2)
    assert cpu_kernels.blend_points(bank, many, ids.numpy(), dist.numpy(), QueryConfig()) is None
    few = many[:100]
    ids, dist = FieldIndex(bank).knn(few, 2)
    assert cpu_kernels.blend_points(bank, few, ids.numpy(), dist.numpy(), QueryConfig()) is not None
    hashed = make_bank("hashgrid")
    ids, dist = FieldIndex(hashed).knn(few, 2)
    assert cpu_kernels.blend_points(hashed, few, ids.numpy(), dist.numpy(), QueryConfig()) is None
    # ids that this bank does not have (e.g. from a stale index) are never read unchecked
    bad = ids.numpy().copy()
    bad[0, 0] = bank.capacity
    assert cpu_kernels.blend_points(bank, few, bad, dist.numpy(), QueryConfig()) is None
    # and inputs of mismatched shapes
    ids, dist = ids.numpy(), dist.numpy()
    assert cpu_kernels.blend_points(bank, few, ids[:, :0], dist[:, :0], QueryConfig()) is None
    assert cpu_kernels.blend_points(bank, few, ids[:50], dist[:50], QueryConfig()) is None
    assert cpu_kernels.blend_points(bank, few, ids, dist[:, :1], QueryConfig()) is None


def test_removed_fields_and_growth_after_the_compile() -> None:
    """The kernel reads the bank's current arrays: a removed slot in the middle and a capacity
    that doubled after the kernels were compiled."""
    bank = make_bank("permutohedral", levels=12)  # capacity 8, 5 fields
    bank.remove_fields(torch.tensor([1]))
    bank.add_fields(torch.rand(9, 3) * 3, [3] * 9)
    assert bank.capacity > 8
    ref, got = both_paths(bank, query_points(bank, 2000, seed=6), QueryConfig())
    assert torch.equal(got.observed, ref.observed)
    torch.testing.assert_close(got.s, ref.s, atol=2e-6, rtol=1e-5)


def test_concurrent_calls_agree() -> None:
    bank = make_bank("permutohedral", levels=12)
    p_W = query_points(bank, 3000, seed=7)
    index, cfg = FieldIndex(bank), QueryConfig()
    ref = blend(bank, index, p_W, cfg).s
    results: list[torch.Tensor] = []
    threads = [
        threading.Thread(target=lambda: results.append(blend(bank, index, p_W, cfg).s))
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(results) == 4 and all(torch.equal(r, ref) for r in results)


@pytest.mark.parametrize("k", [1, 2, 4, 7])
def test_brute_force_knn_equals_kd_tree(k: int) -> None:
    bank = make_bank("permutohedral", levels=12)  # 5 fields: k = 7 leaves 2 missing
    p_W = query_points(bank, 2000, seed=4)
    for max_distance_m in (np.inf, 1.5):
        ref_ids, ref_d = FieldIndex(bank, kernels=False).knn(p_W, k, max_distance_m)
        ids, d = FieldIndex(bank).knn(p_W, k, max_distance_m)
        assert torch.equal(ids, ref_ids)
        torch.testing.assert_close(d, ref_d)
        assert torch.all(torch.isinf(d[ids < 0]))


def test_brute_force_knn_edge_cases() -> None:
    centers = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert cpu_kernels.knn(np.zeros((3, 3), np.float32), centers, 0, 1.0) is None
    pts = np.array([[np.nan, 0, 0], [0.1, 0, 0], [np.inf, 0, 0]], np.float32)
    rows, dist = cpu_kernels.knn(pts, centers, 2, np.inf)
    assert rows.tolist() == [[-1, -1], [0, 1], [-1, -1]]
    assert np.isinf(dist[[0, 2]]).all() and dist[1].tolist() == pytest.approx([0.1, 0.9])
    rows, _ = cpu_kernels.knn(pts[1:2], centers, 2, -1.0)  # a negative bound finds nothing
    assert rows.tolist() == [[-1, -1]]


def test_mapper_switch_and_input_checks() -> None:
    from ngm_service.config import load_settings
    from ngm_service.core.errors import InvalidInput
    from ngm_service.engine.mapper import Mapper

    settings = load_settings("cpu", device="cpu")
    mapper = Mapper.from_settings(settings)
    assert mapper.index.kernels and cpu_kernels.ready() is not None
    with pytest.raises(InvalidInput, match="p_W: holds NaN"):
        mapper.sdf(np.array([[0.0, np.nan, 0.0]], np.float32))
    with pytest.raises(InvalidInput, match=r"p_W: expected \[N, 3\]"):
        mapper.sdf(np.zeros((4, 2), np.float32))
    off = settings.model_copy(
        update={"queries": settings.queries.model_copy(update={"cpu_kernels": False})}
    )
    assert not Mapper.from_settings(off).index.kernels


def test_compiled_kernels_refuse_other_types() -> None:
    """After the warm-up a call with other types raises (and callers fall back) instead of
    stalling a query on a compile of several seconds."""
    nk = cpu_kernels.ready()
    ids = np.zeros((4, 2), np.int64)
    dist = np.zeros((4, 2), np.float32)
    with pytest.raises(TypeError):
        nk.knn_brute(np.zeros((4, 3), np.float64), np.zeros((2, 3)), 1.0, ids, dist)
    # the wrapper converts its inputs, so the same call through it answers
    rows, d = cpu_kernels.knn(np.zeros((4, 3), np.float64), np.zeros((2, 3)), 2, 1.0)
    assert rows.shape == (4, 2) and np.all(d == 0.0)


def test_finite_difference_gradient_through_the_kernel() -> None:
    from ngm_service.queries.sdf import sdf_gradient

    bank = make_bank("permutohedral", levels=12)
    p_W = query_points(bank, 400, seed=8)
    cfg = QueryConfig(gradient_mode="fd")
    off = cfg.model_copy(update={"cpu_kernels": False})
    ref = sdf_gradient(bank, FieldIndex(bank, kernels=False), p_W, off)
    got = sdf_gradient(bank, FieldIndex(bank), p_W, cfg)
    assert ref.abs().max() > 0
    torch.testing.assert_close(got, ref, atol=2e-3, rtol=1e-3)  # differences of 1e-6 / 1e-2 m


def test_compile_failure_leaves_the_torch_path(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(cpu_kernel_build, "_STATE", cpu_kernel_build._State())

    def broken(_nk) -> None:
        raise RuntimeError("no LLVM today")

    monkeypatch.setattr(cpu_kernel_build, "_run_tiny", broken)
    assert cpu_kernels.prepare() is None and cpu_kernels.ready() is None
    assert "no LLVM today" in caplog.text
    bank = make_bank("permutohedral", levels=12)
    p_W = query_points(bank, 300, seed=9)
    calls = []
    original = bank.infer_pairs
    bank.infer_pairs = lambda *a, **k: calls.append(1) or original(*a, **k)
    out = blend(bank, FieldIndex(bank), p_W, QueryConfig())
    assert calls == [1] and out.s.shape == (300,)


def test_kernel_skips_only_the_networks_of_fields_that_never_trained() -> None:
    """With the prior, a field's output layer starts at zero, so before its first step its
    residual is zero and the kernel skips its network: the answers equal the torch path's,
    which evaluates every network, and a field that trained is evaluated."""
    from ngm_service.map.config import EncodingConfig, MapConfig, PriorConfig
    from ngm_service.map.field_bank import FieldBank

    cfg = MapConfig(
        initial_capacity=8,
        encoding=EncodingConfig(compile="off", init_scale=0.1, levels=12),
        prior=PriorConfig(enabled=True, voxel_size_m=0.25),
    )
    bank = FieldBank(cfg, "cpu", seed=1)
    ids = bank.add_fields(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1.5, 0]]), [0, 0, 1])
    bank.prior.store_dense(ids, int(0.2 * 32767), 1)  # observed everywhere, s = 0.2
    trained = ids[:2]
    g = torch.Generator().manual_seed(4)
    bank.params["w2"][trained] = torch.randn(2, *bank.params["w2"].shape[1:], generator=g)
    bank.iterations[trained] = 3
    p_W = query_points(bank, 3000, seed=5)
    ref, got = both_paths(bank, p_W, QueryConfig())
    assert torch.equal(got.observed, ref.observed)
    torch.testing.assert_close(got.s, ref.s, atol=2e-6, rtol=1e-5)
    assert (ref.s[ref.observed] - 0.2).abs().max() > 0.01, "the trained residuals count"
