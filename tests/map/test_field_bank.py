"""Field bank: vectorised evaluation, growth, independent initialisation, state."""

from __future__ import annotations

import pytest
import torch

from ngm_service.core.errors import IncompatibleState
from ngm_service.core.growth import grown
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import PARAM_NAMES, FieldBank


def make_bank(kind: str = "permutohedral", capacity: int = 4, seed: int = 0) -> FieldBank:
    cfg = MapConfig(
        initial_capacity=capacity, encoding=EncodingConfig(kind=kind, compile="off", init_scale=0.1)
    )
    return FieldBank(cfg, "cpu", seed=seed)


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_vectorised_forward_equals_per_field_loop(kind: str) -> None:
    bank = make_bank(kind)
    ids = bank.add_fields(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]]), [0, 0, 1])
    g = torch.Generator().manual_seed(0)
    p_W = bank.centers_W()[ids][:, None] + torch.rand(3, 50, 3, generator=g) - 0.5
    batched = bank.forward(ids, p_W)
    for i, f in enumerate(ids):
        single = bank.forward(f[None], p_W[i : i + 1])
        torch.testing.assert_close(batched[i], single[0], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(bank.infer(ids, p_W), batched)


def test_fields_start_independent() -> None:
    bank = make_bank()
    ids = bank.add_fields(torch.zeros(2, 3), [0, 0])
    for name in PARAM_NAMES:
        assert not torch.equal(bank.params[name][ids[0]], bank.params[name][ids[1]]), name
    p_W = torch.rand(1, 20, 3).expand(2, -1, -1)
    out = bank.forward(ids, p_W)
    assert not torch.allclose(out[0], out[1])


def test_growth_beyond_capacity_keeps_fields() -> None:
    bank = make_bank(capacity=2)
    first = bank.add_fields(torch.zeros(2, 3), [0, 0])
    p_W = torch.rand(2, 10, 3)
    before = bank.forward(first, p_W)
    v0 = bank.version
    more = bank.add_fields(torch.ones(5, 3), [1] * 5)
    assert bank.capacity == 10  # 2 -> 10: grows by a quarter, at least 8 slots
    assert bank.version > v0
    assert set(more.tolist()).isdisjoint(first.tolist())
    torch.testing.assert_close(bank.forward(first, p_W), before, atol=0, rtol=0)
    assert bank.alive.sum() == 7
    assert (bank.parent[more] == 1).all() and (bank.iterations[more] == 0).all()


def test_growth_holds_at_most_one_old_tensor_at_a_time(monkeypatch) -> None:
    """Growth replaces the per-slot tensors one by one: when a tensor grows, every tensor
    grown before it has released its old rows (peak = the bank + one tensor's new rows, not
    the old and the new bank at once: what fits a card's memory)."""
    import gc
    import weakref

    from ngm_service.map import field_bank

    bank = make_bank(capacity=2)
    bank.add_fields(torch.zeros(2, 3), [0, 0])
    olds: list[weakref.ref] = []

    def tracked(t, rows, fill=0):
        gc.collect()
        held = [r for r in olds if r() is not None]
        assert not held, f"{len(held)} old tensors still held while growing the next"
        olds.append(weakref.ref(t))
        return grown(t, rows, fill)

    monkeypatch.setattr(field_bank, "grown", tracked)
    bank.add_fields(torch.ones(5, 3), [1] * 5)
    assert bank.capacity == 10 and len(olds) >= 3 * len(PARAM_NAMES)  # params + 2 moments


def test_remove_and_reuse_slot() -> None:
    bank = make_bank()
    ids = bank.add_fields(torch.zeros(3, 3), [0, 0, 0])
    old = bank.params["table"][ids[1]].clone()
    bank.moments["w1"][0][ids[1]] = 1.0
    bank.remove_fields(ids[1:2])
    assert bank.alive_ids().tolist() == [int(ids[0]), int(ids[2])]
    assert int(bank.parent[ids[1]]) == -1
    new = bank.add_fields(torch.ones(1, 3), [5])
    assert int(new) == int(ids[1])
    assert not torch.equal(bank.params["table"][new[0]], old)
    assert (bank.moments["w1"][0][new] == 0).all()
    torch.testing.assert_close(bank.centers_W()[new[0]], torch.ones(3))


def test_state_dict_round_trip() -> None:
    bank = make_bank()
    ids = bank.add_fields(torch.rand(3, 3), [0, 1, 2])
    p_W = torch.rand(3, 8, 3)
    other = make_bank(seed=7)
    other.load_state_dict(bank.state_dict())
    torch.testing.assert_close(other.forward(ids, p_W), bank.forward(ids, p_W), atol=0, rtol=0)
    assert other.version == bank.version and other.capacity == bank.capacity
    assert torch.equal(
        other.add_fields(torch.zeros(1, 3), [0]), bank.add_fields(torch.zeros(1, 3), [0])
    )
    assert bank.memory_mb() > 0


def test_forward_transforms_into_the_field_frame() -> None:
    # Finest level 1 cm: at the default 1e-4 of the cube, float32 round-off of the rotated
    # coordinates can legitimately flip a lattice vertex.
    cfg = MapConfig(encoding=EncodingConfig(compile="off", init_scale=0.1, finest_scale=1e-2))
    bank = FieldBank(cfg, "cpu")
    ids = bank.add_fields(torch.zeros(1, 3), [0])
    p_W = torch.rand(1, 10, 3, generator=torch.Generator().manual_seed(0)) - 0.5
    before = bank.forward(ids, p_W)
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T[:3, 3] = torch.tensor([1.0, 2, 3])
    bank.set_poses(ids, T[None])
    moved = p_W @ T[:3, :3].T + T[:3, 3]
    torch.testing.assert_close(bank.forward(ids, moved), before, atol=1e-4, rtol=1e-4)


def test_state_of_other_encoding_settings_is_refused_unchanged() -> None:
    bank = make_bank()
    bank.add_fields(torch.rand(3, 3), [0, 1, 2])
    cfg = MapConfig(encoding=EncodingConfig(levels=3, log2_table_size=8, compile="off"))
    other = FieldBank(cfg, "cpu")
    before = {k: v.clone() for k, v in other.params.items()}
    with pytest.raises(IncompatibleState, match=r"table .*levels"):
        other.load_state_dict(bank.state_dict())
    assert all(torch.equal(before[k], other.params[k]) for k in before)
    assert other.capacity == cfg.initial_capacity
