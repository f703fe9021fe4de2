"""Row-sparse Adam: equals torch Adam per field, leaves other rows bit-identical."""

from __future__ import annotations

import pytest
import torch

from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.training.optim import MaskedAdam, leaf_params


def small_bank() -> FieldBank:
    cfg = MapConfig(
        encoding=EncodingConfig(compile="off", levels=4, log2_table_size=8, init_scale=0.1)
    )
    bank = FieldBank(cfg, "cpu")
    bank.add_fields(torch.rand(4, 3), [0] * 4)
    return bank


def loss_of(bank: FieldBank, ids: torch.Tensor, leaves: dict, p_W: torch.Tensor) -> torch.Tensor:
    return bank.forward(ids, p_W, leaves).square().mean()


@pytest.mark.parametrize("fused", [True, False])
def test_matches_torch_adam_with_per_field_steps(fused: bool) -> None:
    bank = small_bank()
    opt = MaskedAdam(lr=1e-2, eps=1e-15, weight_decay=1e-5)
    opt._fused = fused and opt._fused  # also cover the unfused reference arithmetic
    g = torch.Generator().manual_seed(0)
    p_W = torch.rand(1, 64, 3, generator=g)
    # Field 1 takes two steps first, then field 0 joins: each keeps its own bias correction.
    f1 = torch.tensor([1])
    ref = {k: v[1:2].clone().requires_grad_() for k, v in bank.params.items()}
    torch_opt = torch.optim.Adam(list(ref.values()), lr=1e-2, eps=1e-15, weight_decay=1e-5)
    for _ in range(3):
        leaves = leaf_params(bank, f1)
        loss_of(bank, f1, leaves, p_W).backward()
        opt.step(bank, f1, leaves)
        torch_opt.zero_grad()
        loss_of(bank, f1, ref, p_W).backward()
        torch_opt.step()
    for k in ref:
        torch.testing.assert_close(bank.params[k][1:2], ref[k].detach(), atol=1e-6, rtol=1e-5)
    assert bank.iterations[:2].tolist() == [0, 3]
    both = torch.tensor([0, 1])
    leaves = leaf_params(bank, both)
    loss_of(bank, both, leaves, p_W.expand(2, -1, -1)).backward()
    opt.step(bank, both, leaves)
    assert bank.iterations[:2].tolist() == [1, 4]


def test_unsampled_rows_are_bit_identical() -> None:
    bank = small_bank()
    bank.moments["table"][0][2] = 0.5  # non-zero moments that stock Adam would keep applying
    before = {k: v.clone() for k, v in bank.params.items()}
    mom = {k: (m.clone(), v.clone()) for k, (m, v) in bank.moments.items()}
    ids = torch.tensor([0, 3])
    opt = MaskedAdam(lr=1e-2, weight_decay=1e-5)
    for _ in range(2):
        leaves = leaf_params(bank, ids)
        loss_of(bank, ids, leaves, torch.rand(2, 32, 3)).backward()
        opt.step(bank, ids, leaves)
    for k in bank.params:
        for r in (1, 2):
            assert torch.equal(bank.params[k][r], before[k][r]), k
            assert torch.equal(bank.moments[k][0][r], mom[k][0][r])
            assert torch.equal(bank.moments[k][1][r], mom[k][1][r])
        assert not torch.equal(bank.params[k][0], before[k][0])
    assert bank.iterations.tolist()[:4] == [2, 0, 0, 2]


def test_repeated_padding_rows_are_skipped() -> None:
    bank = small_bank()
    ids = torch.tensor([2, 2])  # second row is padding (a repeat)
    before = bank.params["w1"][2].clone()
    leaves = leaf_params(bank, ids)
    loss_of(bank, ids, leaves, torch.rand(2, 16, 3)).backward()
    valid = torch.tensor([True, False])
    MaskedAdam(lr=1e-2).step(bank, ids, leaves, valid, distinct=False)
    assert int(bank.iterations[2]) == 1
    assert not torch.equal(bank.params["w1"][2], before)


def test_invalid_rows_are_written_back_unchanged() -> None:
    """A masked row keeps its parameters, moments and step count bit for bit, though its
    leaf has a gradient (the fixed-shape step of the GPU path writes every row back)."""
    bank = small_bank()
    bank.moments["table"][0][3] = 0.5
    ids = torch.tensor([1, 3])
    before = {k: v[3].clone() for k, v in bank.params.items()}
    mom = {k: (m[3].clone(), v[3].clone()) for k, (m, v) in bank.moments.items()}
    leaves = leaf_params(bank, ids)
    loss_of(bank, ids, leaves, torch.rand(2, 16, 3)).backward()
    assert leaves["w1"].grad[1].abs().sum() > 0
    MaskedAdam(lr=1e-2).step(bank, ids, leaves, torch.tensor([True, False]))
    for k in bank.params:
        assert torch.equal(bank.params[k][3], before[k]), k
        assert torch.equal(bank.moments[k][0][3], mom[k][0]), k
        assert torch.equal(bank.moments[k][1][3], mom[k][1]), k
    assert not torch.equal(bank.params["w1"][1], leaves["w1"][0].detach())
    assert bank.iterations.tolist()[:4] == [0, 1, 0, 0]
