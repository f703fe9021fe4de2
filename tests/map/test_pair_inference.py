"""Pair inference (the query fast path) equals the batched per-field evaluation."""

from __future__ import annotations

import pytest
import torch

from ngm_service.map import pair_inference
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank


def make_bank(kind: str, compile_mode: str = "off", levels: int = 16) -> FieldBank:
    cfg = MapConfig(
        initial_capacity=8,
        encoding=EncodingConfig(kind=kind, compile=compile_mode, init_scale=0.1, levels=levels),
    )
    bank = FieldBank(cfg, "cpu", seed=1)
    centers = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [3, 1, 0], [0, 0, 1]])
    bank.add_fields(centers, [0, 0, 1, 1, 2])
    # rotated fields: pair inference must apply each field's full pose, not just the centre
    angle = torch.tensor(0.7)
    R = torch.tensor([[angle.cos(), -angle.sin(), 0], [angle.sin(), angle.cos(), 0], [0, 0, 1.0]])
    T = bank.T_W_F[2].clone()
    T[:3, :3] = R
    bank.set_poses(torch.tensor([2]), T[None])
    return bank


def random_pairs(bank: FieldBank, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ids = bank.alive_ids()
    field = ids[torch.randint(0, ids.numel(), (n,), generator=g)]
    p_W = bank.centers_W()[field] + (torch.rand(n, 3, generator=g) - 0.5) * 2 * bank.radius_m
    return field, p_W


def per_field_loop(bank: FieldBank, field: torch.Tensor, p_W: torch.Tensor) -> torch.Tensor:
    out = torch.empty(field.shape[0], 4)
    for f in field.unique():
        sel = field == f
        out[sel] = bank.infer(f[None], p_W[sel][None])[0]
    return out


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_pairs_equal_per_field_evaluation(kind: str) -> None:
    bank = make_bank(kind)
    field, p_W = random_pairs(bank, 3000)
    got = bank.infer_pairs(field, p_W)
    torch.testing.assert_close(got, per_field_loop(bank, field, p_W), atol=1e-5, rtol=1e-5)


def test_several_buckets_and_padding(monkeypatch: pytest.MonkeyPatch) -> None:
    bank = make_bank("permutohedral")
    monkeypatch.setattr(pair_inference, "PAIR_BUCKETS", (64, 256))
    monkeypatch.setattr(pair_inference, "_SMALL_CALLS_PER_LARGE", 2)
    field, p_W = random_pairs(bank, 1000, seed=3)
    # 3 full large buckets; the tail of 232 needs 4 small calls > 2: one padded large bucket
    assert pair_inference.bucket_chunks(1000) == [(i, min(i + 256, 1000), 256) for i in
                                                  range(0, 1000, 256)]  # fmt: skip
    got = bank.infer_pairs(field, p_W)
    torch.testing.assert_close(got, per_field_loop(bank, field, p_W), atol=1e-5, rtol=1e-5)
    few = bank.infer_pairs(field[:10], p_W[:10])  # one padded bucket of 64
    torch.testing.assert_close(few, got[:10], atol=1e-6, rtol=1e-6)
    # a tail of 100 takes 2 small calls (the last one padded)
    assert pair_inference.bucket_chunks(868) == [
        (0, 256, 256), (256, 512, 256), (512, 768, 256), (768, 832, 64), (832, 868, 64),
    ]  # fmt: skip
    assert pair_inference.bucket_count(868) == 5 and pair_inference.bucket_chunks(0) == []
    tail = bank.infer_pairs(field[:868], p_W[:868])
    torch.testing.assert_close(tail, got[:868], atol=1e-6, rtol=1e-6)


def test_copied_tables_beyond_int32_offsets(monkeypatch: pytest.MonkeyPatch) -> None:
    """Banks whose flat offsets would overflow int32 evaluate from copies of the used tables."""
    bank = make_bank("permutohedral")
    field, p_W = random_pairs(bank, 500, seed=5)
    direct = bank.infer_pairs(field, p_W)
    monkeypatch.setattr(pair_inference, "_INT32_LIMIT", bank.encoding.field_stride * 2)
    torch.testing.assert_close(bank.infer_pairs(field, p_W), direct, atol=0, rtol=0)


def test_empty_and_order_preserved() -> None:
    bank = make_bank("permutohedral")
    assert bank.infer_pairs(torch.zeros(0, dtype=torch.long), torch.zeros(0, 3)).shape == (0, 4)
    field, p_W = random_pairs(bank, 200, seed=7)
    perm = torch.randperm(200, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        bank.infer_pairs(field[perm], p_W[perm]), bank.infer_pairs(field, p_W)[perm]
    )


def test_mlp_rows_cover_every_pair_once() -> None:
    field = torch.tensor([0, 0, 0, 2, 2, 5] + [7] * 300)
    slot, row_field, n = pair_inference.mlp_layout(field, n_fields=len(field), capacity=8)
    assert len(set(slot.tolist())) == len(field)
    assert (row_field[slot // n] == field).all()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile itself
def test_compiled_pairs_match_eager(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled bucket kernels (dynamic table size) give the eager answer, before and
    after the bank grows."""
    monkeypatch.setattr(pair_inference, "PAIR_BUCKETS", (512, 2048))
    eager = make_bank("permutohedral", levels=4)
    compiled = make_bank("permutohedral", compile_mode="on", levels=4)
    compiled.warm_up_pairs(wait=True)
    field, p_W = random_pairs(eager, 2600, seed=9)  # one large bucket and a small tail
    assert [b for *_, b in pair_inference.bucket_chunks(2600)] == [2048, 512, 512]
    want = eager.infer_pairs(field, p_W)
    torch.testing.assert_close(compiled.infer_pairs(field, p_W), want, atol=1e-5, rtol=1e-5)
    if not compiled.encoding.compile_active:
        pytest.skip("torch.compile is unavailable here; the eager fallback was used")
    # the warm-up compiled exactly the shapes that queries use (no evaluation, no new shape)
    ready = compiled.encoding._infer_fn._ready
    assert list(ready.values()) == [True, True]
    compiled.infer_pairs(field[:10], p_W[:10], compile_new_shapes=True)
    assert len(ready) == 2
    for bank in (eager, compiled):  # growth reallocates the tables: no recompile needed
        bank.add_fields(torch.rand(20, 3), [3] * 20)
    torch.testing.assert_close(
        compiled.infer_pairs(field, p_W), eager.infer_pairs(field, p_W), atol=1e-5, rtol=1e-5
    )
