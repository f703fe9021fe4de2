"""Keyframe store: growth, slot reuse, compact depth, batched gathers, poses, state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.core.errors import InvalidInput, UnknownKeyframe
from ngm_service.core.protocols import KeyframeSource
from ngm_service.core.types import Intrinsics, Keyframe
from ngm_service.storage.keyframes import KeyframeStore

K = Intrinsics(10.0, 10.0, 3.5, 2.5, 8, 6)


def kf(i: int, seed: int = 0, hw: tuple[int, int] = (6, 8)) -> Keyframe:
    rng = np.random.default_rng(seed + i)
    rgb = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 12.0, hw).astype(np.float32)
    depth[0, 0] = 0.0
    T = np.eye(4)
    T[:3, 3] = [i, 0, 0]
    return Keyframe(i, float(i), rgb, depth, K, T)


def test_grows_beyond_initial_capacity() -> None:
    store = KeyframeStore(initial_capacity=2)
    frames = [kf(i) for i in range(9)]
    for f in frames:
        store.add(f)
    assert len(store) == 9 and store.capacity >= 9
    assert isinstance(store, KeyframeSource)
    for f in frames:
        np.testing.assert_array_equal(store.rgb_image(f.keyframe_id), f.rgb)
        np.testing.assert_allclose(store.depth_image(f.keyframe_id), f.depth_m, atol=1.3e-4)
    assert store.memory_mb() > 0


def test_remove_frees_the_slot_for_reuse() -> None:
    store = KeyframeStore(initial_capacity=2)
    store.add(kf(0))
    s1 = store.add(kf(1))
    store.remove(1)
    assert 1 not in store and 0 in store and len(store) == 1
    assert store.add(kf(7)) == s1
    assert store.capacity == 2
    with pytest.raises(UnknownKeyframe):
        store.remove(1)
    assert store.ids() == [0, 7]


def test_batched_gathers_and_poses() -> None:
    store = KeyframeStore()
    frames = [kf(i) for i in range(3)]
    for f in frames:
        store.add(f)
    slots = store.slots()
    assert store.slot_ids(slots).tolist() == [0, 1, 2]
    v = torch.tensor([0, 5, 3])
    u = torch.tensor([0, 7, 2])
    d = store.depth_at(slots, v, u)
    rgb = store.rgb_at(slots, v, u)
    for j, f in enumerate(frames):
        assert abs(float(d[j]) - f.depth_m[v[j], u[j]]) < 1.3e-4
        np.testing.assert_allclose(rgb[j].numpy(), f.rgb[v[j], u[j]] / 255.0, atol=1e-6)
    assert float(d[0]) == 0.0
    T = np.eye(4)
    T[:3, 3] = [0, 0, 9]
    store.set_pose(1, T)
    assert store.poses_W_C(slots)[1, 2, 3] == 9.0
    torch.testing.assert_close(store.intrinsics(slots)[0], torch.tensor([10.0, 10.0, 3.5, 2.5]))
    with pytest.raises(UnknownKeyframe):
        store.set_pose(5, T)


def test_rejects_bad_images() -> None:
    store = KeyframeStore()
    store.add(kf(0))
    with pytest.raises(InvalidInput):
        store.add(kf(1, hw=(4, 4)))
    bad = kf(2)
    with pytest.raises(InvalidInput):
        store.add(Keyframe(2, 0.0, bad.rgb[..., :2], bad.depth_m, K, bad.T_W_C))


def test_state_dict_round_trip() -> None:
    store = KeyframeStore(initial_capacity=2)
    for i in range(3):
        store.add(kf(i))
    store.remove(1)
    other = KeyframeStore()
    other.load_state_dict(store.state_dict())
    assert other.ids() == [0, 2]
    np.testing.assert_array_equal(other.depth_image(2), store.depth_image(2))
    np.testing.assert_array_equal(other.pose(2), store.pose(2))
