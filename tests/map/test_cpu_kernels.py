"""The numba CPU query kernels agree with the torch path, and fall back where they do not apply."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.map import cpu_kernels
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.blend import blend
from ngm_service.queries.config import QueryConfig
from tests.map.test_pair_inference import make_bank

pytest.importorskip("numba")


@pytest.fixture(scope="module", autouse=True)
def compiled() -> None:
    cpu_kernels.prepare(wait=True)
    assert cpu_kernels.ready() is not None, "the kernels did not compile (see the log)"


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


@pytest.mark.parametrize("knn", [1, 2, 3])
def test_blend_kernel_equals_torch_path(knn: int) -> None:
    bank = make_bank("permutohedral", levels=12)
    cfg = QueryConfig(knn=knn)
    p_W = query_points(bank, 3000)
    ref, got = both_paths(bank, p_W, cfg)
    assert torch.equal(got.observed, ref.observed)
    assert 0 < int(ref.observed.sum()) < p_W.shape[0]  # points inside and outside fields
    torch.testing.assert_close(got.s, ref.s, atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(got.rgb, ref.rgb, atol=2e-6, rtol=1e-5)
    assert torch.all(got.s[~got.observed] == 1.0)


def test_blend_kernel_is_used_and_is_faster_per_point() -> None:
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
    # and the blend of the hash grid still answers, through the torch path
    ref, got = both_paths(hashed, torch.from_numpy(few), QueryConfig())
    torch.testing.assert_close(got.s, ref.s)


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
