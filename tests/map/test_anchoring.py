"""Anchoring: graph updates move fields rigidly with their parents; removal re-parents."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from ngm_service.map.anchoring import Anchors
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank


def make_bank(capacity: int = 8, small: bool = False) -> FieldBank:
    # Finest level 1 cm so that float32 round-off of moved points cannot flip a lattice vertex.
    enc = EncodingConfig(compile="off", init_scale=0.1, finest_scale=1e-2)
    if small:  # 1000 full-size fields would allocate 2 GB
        enc = EncodingConfig(compile="off", levels=2, log2_table_size=6)
    cfg = MapConfig(initial_capacity=capacity, encoding=enc)
    return FieldBank(cfg, "cpu")


def pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_graph_update_moves_fields_with_their_parent() -> None:
    bank = make_bank()
    anchors = Anchors(bank)
    anchors.add_keyframe(0, pose(0.0, (0, 0, 0)))
    anchors.add_keyframe(1, pose(0.3, (2, 0, 0)))
    ids0 = bank.add_fields(torch.tensor([[0.5, 0, 0], [0, 1, 0]]), [0, 0])
    ids1 = bank.add_fields(torch.tensor([[2.5, 0.5, 0]]), [1])
    anchors.attach(torch.cat([ids0, ids1]))
    g = torch.Generator().manual_seed(0)
    ids = torch.cat([ids0, ids1])
    p_W = bank.centers_W()[ids][:, None] + torch.rand(3, 30, 3, generator=g) - 0.5
    before_local = bank.to_unit_cube(ids, p_W)
    before = bank.forward(ids, p_W)
    v0 = bank.version

    new1 = pose(0.8, (2.2, -0.4, 0.1))
    moved = anchors.apply_graph_update({0: pose(0.0, (0, 0, 0)), 1: new1, 99: np.eye(4)})
    assert moved.tolist() == ids1.tolist()
    assert bank.version > v0
    # Fields of keyframe 0 did not move at all.
    torch.testing.assert_close(bank.forward(ids0, p_W[:2]), before[:2], atol=0, rtol=0)
    # The field of keyframe 1 moved by exactly the keyframe correction.
    delta = torch.from_numpy(new1 @ np.linalg.inv(pose(0.3, (2, 0, 0)))).float()
    p_moved = p_W[2:] @ delta[:3, :3].T + delta[:3, 3]
    torch.testing.assert_close(
        bank.to_unit_cube(ids1, p_moved), before_local[2:], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(bank.forward(ids1, p_moved), before[2:], atol=1e-4, rtol=1e-4)
    assert np.allclose(anchors.keyframe_pose(1), new1)


def test_repeated_updates_do_not_drift() -> None:
    bank = make_bank()
    anchors = Anchors(bank)
    anchors.add_keyframe(0, np.eye(4))
    ids = bank.add_fields(torch.tensor([[3.0, 1.0, 0.5]]), [0])
    T0 = bank.T_W_F[ids].clone()
    rng = np.random.default_rng(0)
    for _ in range(200):
        anchors.apply_graph_update({0: pose(rng.uniform(-3, 3), tuple(rng.normal(size=3)))})
    anchors.apply_graph_update({0: np.eye(4)})
    torch.testing.assert_close(bank.T_W_F[ids], T0, atol=1e-6, rtol=0)


@pytest.mark.parametrize("rule", ["closest", "creator"])
def test_keyframe_removal_reparents_without_moving(rule: str) -> None:
    bank = make_bank()
    anchors = Anchors(bank, rule=rule)
    for k, x in ((0, 0.0), (1, 5.0), (2, 10.0)):
        anchors.add_keyframe(k, pose(0.0, (x, 0, 0)))
    ids = bank.add_fields(torch.tensor([[4.0, 0, 0], [6.0, 0, 0]]), [1, 1])
    T_before = bank.T_W_F[ids].clone()
    anchors.apply_graph_update({}, removed=[1])
    assert 1 not in anchors.keyframe_ids()
    parents = bank.parent[ids].tolist()
    assert parents == ([0, 2] if rule == "closest" else [2, 2])
    torch.testing.assert_close(bank.T_W_F[ids], T_before, atol=0, rtol=0)
    # The new parent now carries the fields.
    moved = anchors.apply_graph_update({2: pose(0.0, (11.0, 0, 0))})
    assert int(ids[1]) in moved.tolist()
    assert torch.allclose(bank.centers_W()[ids[1]], torch.tensor([7.0, 0, 0]))


def test_closest_rule_adopts_fields_seen_by_a_closer_keyframe() -> None:
    from ngm_service.core.types import Intrinsics

    bank = make_bank()
    anchors = Anchors(bank, rule="closest")
    anchors.add_keyframe(0, np.eye(4))
    ids = bank.add_fields(torch.tensor([[0.0, 0, 6.0], [0.0, 0, -6.0]]), [0, 0])
    k = Intrinsics(20.0, 20.0, 19.5, 14.5, 40, 30)
    depth = np.full((30, 40), 9.0, np.float32)  # a wall behind the first field
    adopted = anchors.add_keyframe(1, pose(0.0, (0, 0, 3.0)), depth, k)
    assert adopted.tolist() == [int(ids[0])]
    assert bank.parent[ids].tolist() == [1, 0]
    creator = Anchors(make_bank(), rule="creator")
    creator.add_keyframe(0, np.eye(4))
    assert creator.add_keyframe(1, np.eye(4), depth, k).numel() == 0


def test_update_of_1000_fields_is_fast() -> None:
    bank = make_bank(capacity=1024, small=True)
    anchors = Anchors(bank)
    for k in range(50):
        anchors.add_keyframe(k, pose(0.0, (k, 0, 0)))
    rng = np.random.default_rng(0)
    bank.add_fields(
        torch.from_numpy(rng.normal(size=(1000, 3))).float(), rng.integers(0, 50, 1000).tolist()
    )
    anchors.apply_graph_update({})  # attaches the new fields
    new = {k: pose(0.01, (k, 0.1, 0)) for k in range(50)}
    t0 = time.perf_counter()
    moved = anchors.apply_graph_update(new)
    elapsed = time.perf_counter() - t0
    assert moved.numel() == 1000
    assert elapsed < 0.1  # the target is 20 ms; generous for a shared CI machine
