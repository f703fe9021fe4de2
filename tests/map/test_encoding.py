"""Encodings against per-point reference transcriptions, and the gather's gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.map.config import EncodingConfig
from ngm_service.map.encoding import GatherSoA, make_encoding
from ngm_service.map.encoding_hash import reference_hashgrid
from ngm_service.map.encoding_permuto import reference_permutohedral

REFERENCES = {"permutohedral": reference_permutohedral, "hashgrid": reference_hashgrid}


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
@pytest.mark.parametrize("threads", [True, False])
def test_encoding_matches_reference(kind: str, threads: bool) -> None:
    cfg = EncodingConfig(kind=kind, compile="off", channel_threads=threads)
    enc = make_encoding(cfg)
    g = torch.Generator().manual_seed(1)
    B, N = 2, 40
    # Points slightly beyond the cube as well: the lattice is unbounded.
    u = torch.rand(B, N, 3, generator=g) * 1.2 - 0.1
    shift = enc.shift_init(B, g)
    table = torch.randn(B, enc.features, enc.levels, enc.table_size, generator=g)
    feat = enc.encode(u, table, shift)  # [B, L*C, N]
    assert feat.shape == (B, enc.out_dim, N)
    for b in range(B):
        ref = REFERENCES[kind](
            u[b].numpy(), shift[b].numpy(), cfg, table[b].permute(1, 2, 0).numpy()
        )
        np.testing.assert_allclose(feat[b].T.numpy(), ref, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_weights_are_a_partition_of_unity(kind: str) -> None:
    enc = make_encoding(EncodingConfig(kind=kind, compile="off"))
    g = torch.Generator().manual_seed(2)
    u = torch.rand(3, 100, 3, generator=g)
    idx, w = enc.index_maths(u, enc.shift_init(3, g))
    assert idx.dtype == torch.int32
    assert idx.shape == w.shape == (3, enc.levels, enc.vertices, 100)
    assert (w >= -1e-6).all()
    torch.testing.assert_close(w.sum(2), torch.ones(3, enc.levels, 100), atol=1e-5, rtol=0)
    T, L, C = enc.table_size, enc.levels, enc.features
    lo = (torch.arange(3)[:, None] * C * L * T + torch.arange(L)[None] * T).view(3, L, 1, 1)
    assert ((idx >= lo) & (idx < lo + enc.table_size)).all()


def test_gather_gradients() -> None:
    g = torch.Generator().manual_seed(3)
    idx = torch.randint(0, 50, (2, 3, 4, 7), generator=g, dtype=torch.int32)
    w = torch.rand(2, 3, 4, 7, generator=g, dtype=torch.float64).requires_grad_()
    table = torch.randn(100, generator=g, dtype=torch.float64).requires_grad_()  # 2 channels

    def fn(t: torch.Tensor, ww: torch.Tensor) -> torch.Tensor:
        return GatherSoA.apply(t, idx, ww, True, None, 2, 50)

    assert torch.autograd.gradcheck(fn, (table, w))


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_position_gradient_matches_finite_differences(kind: str) -> None:
    enc = make_encoding(
        EncodingConfig(
            kind=kind,
            compile="off",
            levels=4,
            coarsest_scale=1.0,
            finest_scale=0.1,
            hash_max_resolution=64,
        )
    )
    g = torch.Generator().manual_seed(4)
    # float64 and a tiny step, so that no difference straddles a cell boundary (a kink).
    shift = enc.shift_init(1, g).double()
    table = torch.randn(1, enc.features, enc.levels, enc.table_size, generator=g).double()
    u = (torch.rand(1, 5, 3, generator=g).double() * 0.8 + 0.1).requires_grad_()
    enc.encode(u, table, shift).sum().backward()
    eps = 1e-6
    for i in range(3):
        du = torch.zeros_like(u)
        du[..., i] = eps
        with torch.no_grad():
            fd = (enc.encode(u + du, table, shift) - enc.encode(u - du, table, shift)).sum(1)
        torch.testing.assert_close(u.grad[0, :, i], fd[0] / (2 * eps), atol=1e-4, rtol=1e-4)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile itself
def test_compiled_path_matches_eager() -> None:
    """The compiled index maths and gather (when torch.compile works here) equal eager."""
    g = torch.Generator().manual_seed(5)
    eager = make_encoding(EncodingConfig(compile="off", levels=4))
    compiled = make_encoding(EncodingConfig(compile="auto", levels=4, compile_background=False))
    u = torch.rand(2, 64, 3, generator=g)
    shift = eager.shift_init(2, g)
    table = torch.randn(2, eager.features, eager.levels, eager.table_size, generator=g)
    table.requires_grad_()
    out = compiled.encode(u, table, shift)
    out.square().sum().backward()
    grad = table.grad.clone()
    table.grad = None
    ref = eager.encode(u, table, shift)
    ref.square().sum().backward()
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(grad, table.grad, atol=1e-6, rtol=1e-5)
    if not compiled.compile_active:
        pytest.skip("torch.compile is unavailable here; the eager fallback was used")
