"""RAM-capped keyframe store: bounded image rows, bit-exact spill files, read-back turns,
training on spilled keyframes, state round trips, spill folders and their clean-up."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from ngm_service.core.errors import InvalidInput, UnknownKeyframe
from ngm_service.core.protocols import KeyframeSource
from ngm_service.core.types import Intrinsics, Keyframe
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.storage.capped_store import (
    BYTES_PER_PIXEL,
    CappedKeyframeStore,
    build_keyframe_store,
)
from ngm_service.storage.config import StorageConfig
from ngm_service.storage.keyframes import KeyframeStore
from ngm_service.storage.spill import SpillFolder, sweep_stale
from ngm_service.training.bench_step import box_room_keyframes, build_map
from ngm_service.training.config import TrainingConfig
from ngm_service.training.trainer import Trainer

HW = (6, 8)
K = Intrinsics(10.0, 10.0, 3.5, 2.5, 8, 6)
KF_BYTES = HW[0] * HW[1] * BYTES_PER_PIXEL


def kf(i: int, seed: int = 0) -> Keyframe:
    rng = np.random.default_rng(seed + 100 * i)
    rgb = rng.integers(0, 256, (*HW, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 12.0, HW).astype(np.float32)
    depth[0, 0] = 0.0
    T = np.eye(4)
    T[:3, 3] = [i, 0, 0]
    return Keyframe(i, float(i), rgb, depth, K, T)


def capped(tmp_path: Path, rows: int = 6, **kw) -> CappedKeyframeStore:
    """A store whose MiB cap holds exactly ``rows`` keyframes of ``HW``."""
    return CappedKeyframeStore(
        initial_capacity=2, ram_cap_mb=rows * KF_BYTES / 2**20, spill_dir=tmp_path, **kw
    )


def test_cap_bounds_the_image_rows_in_ram(tmp_path: Path) -> None:
    store = capped(tmp_path)  # 6 rows: 3 resident, 3 read-back
    assert isinstance(store, KeyframeSource)
    for i in range(20):
        store.add(kf(i))
        assert store.image_ram_mb() * 2**20 <= 6 * KF_BYTES
    st = store.stats()
    assert (len(store), st.keyframes_in_ram, st.keyframes_spilled) == (20, 3, 17)
    assert st.keyframes_read_back == 0 and st.spill_mb * 2**20 >= 17 * KF_BYTES
    assert store.slot_ids(store.slots()).tolist() == [17, 18, 19]  # the newest stay
    assert store.all_slots().numel() == 20
    files = sorted(p.name for p in store.spill.path.glob("kf-*.npy"))
    assert len(files) == 2 * 17 and store.spill.path.parent == tmp_path
    for step in range(1, 8):  # one read per step fills the 3 read-back rows, then rotates
        assert store.read_back_step() == 1
        assert store.image_ram_mb() * 2**20 <= 6 * KF_BYTES
        assert store.slots().numel() == 3 + min(step, 3)


def test_spilled_pixels_read_back_bit_identical(tmp_path: Path) -> None:
    store, plain = capped(tmp_path), KeyframeStore()
    frames = [kf(i) for i in range(12)]
    for f in frames:
        store.add(f)
        plain.add(f)
    assert store.stats().keyframes_spilled == 9
    for f in frames:
        np.testing.assert_array_equal(store.rgb_image(f.keyframe_id), f.rgb)
        assert (
            store.depth_image(f.keyframe_id).tobytes() == plain.depth_image(f.keyframe_id).tobytes()
        )
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 12, (500,), generator=gen)
    v, u = (
        torch.randint(0, HW[0], (500,), generator=gen),
        torch.randint(0, HW[1], (500,), generator=gen),
    )
    slot_of = {int(store.slot_ids(s[None])): s for s in store.all_slots()}
    plain_of = {int(plain.slot_ids(s[None])): s for s in plain.all_slots()}
    s_capped = torch.stack([slot_of[int(i)] for i in ids])
    s_plain = torch.stack([plain_of[int(i)] for i in ids])
    assert torch.equal(store.depth_at(s_capped, v, u), plain.depth_at(s_plain, v, u))
    assert torch.equal(store.rgb_at(s_capped, v, u), plain.rgb_at(s_plain, v, u))
    store.read_back_step()  # read-back copies gather from RAM, still bit-identical
    assert torch.equal(store.depth_at(s_capped, v, u), plain.depth_at(s_plain, v, u))


def test_read_back_takes_turns_at_a_bounded_rate(tmp_path: Path) -> None:
    store = capped(tmp_path, reads_per_step=2)  # 3 resident, 3 read-back rows
    for i in range(13):
        store.add(kf(i))
    seen: set[int] = set()
    for _ in range(5):  # 10 spilled, 2 per step: every one visited in 5 steps
        assert store.read_back_step() == 2
        ids = set(store.slot_ids(store.slots()).tolist())
        assert {10, 11, 12} <= ids and len(ids) <= 6
        seen |= ids - {10, 11, 12}
        assert store.stats().keyframes_read_back == len(ids) - 3
    assert seen == set(range(10))
    few = capped(tmp_path / "few")
    for i in range(5):  # 2 spilled fit the cache: read once, then never again
        few.add(kf(i))
    assert few.read_back_step() == 1 and few.read_back_step() == 1
    assert few.read_back_step() == 0 and few.slots().numel() == 5


def test_remove_and_re_add_of_spilled_keyframes(tmp_path: Path) -> None:
    store = capped(tmp_path, rows=2)  # 1 resident, 1 read-back
    for i in range(4):
        store.add(kf(i))
    store.read_back_step()
    store.remove(0)  # the one just read back
    store.remove(1)
    assert store.stats().keyframes_spilled == 1 and 0 not in store
    assert not list(store.spill.path.glob("kf-0.*")) and not list(store.spill.path.glob("kf-1.*"))
    with pytest.raises(UnknownKeyframe):
        store.remove(1)
    new = kf(2, seed=7)  # new content for a spilled id: replaces it, becomes resident
    store.add(new)
    np.testing.assert_array_equal(store.rgb_image(2), new.rgb)
    assert store.slot_ids(store.slots()).tolist() == [2]
    np.testing.assert_array_equal(store.rgb_image(3), kf(3).rgb)  # spilled by the re-add


def test_state_round_trip_keeps_the_newest_resident(tmp_path: Path) -> None:
    store = capped(tmp_path / "a")
    for i in range(10):
        store.add(kf(i))
    store.set_pose(2, np.diag([1.0, 1.0, 1.0, 1.0]) + np.eye(4, k=3) * 5)
    state = store.state_dict()
    other = capped(tmp_path / "b")
    other.load_state_dict(state)
    assert other.ids() == list(range(10)) and other.stats() == store.stats()
    assert other.slot_ids(other.slots()).tolist() == [7, 8, 9]
    np.testing.assert_array_equal(other.pose(2), store.pose(2))
    plain = KeyframeStore()  # the same state dict works with and without a cap
    plain.load_state_dict(state)
    again = capped(tmp_path / "c")
    again.load_state_dict(plain.state_dict())
    for i in range(10):
        np.testing.assert_array_equal(again.rgb_image(i), kf(i).rgb)
        assert again.depth_image(i).tobytes() == store.depth_image(i).tobytes()
    assert again.slot_ids(again.slots()).tolist() == [7, 8, 9]


def test_cap_too_small_and_bad_settings_are_refused(tmp_path: Path) -> None:
    store = capped(tmp_path, rows=1)
    for _ in range(2):  # refused every time, not only the first
        with pytest.raises(InvalidInput, match="keyframe_ram_mb"):
            store.add(kf(0))
    assert len(store) == 0
    with pytest.raises(ValueError, match="max_in_ram"):
        CappedKeyframeStore(max_in_ram=1, spill_dir=tmp_path)
    with pytest.raises(ValueError):
        StorageConfig(keyframe_ram_mb=0)


def test_count_cap_and_factory(tmp_path: Path) -> None:
    assert type(build_keyframe_store(StorageConfig(keyframe_ram_mb=None))) is KeyframeStore
    assert isinstance(build_keyframe_store(StorageConfig()), CappedKeyframeStore)  # capped
    cfg = StorageConfig(data_dir=tmp_path, max_keyframes_in_ram=3, read_back_keyframes=1)
    store = build_keyframe_store(cfg)
    assert isinstance(store, CappedKeyframeStore)
    assert store.spill.path.parent == tmp_path / "spill"
    for i in range(5):
        store.add(kf(i))
    assert store.stats().keyframes_in_ram == 2 and store.stats().keyframes_spilled == 3
    store.close()
    assert not store.spill.path.exists() and (tmp_path / "spill").is_dir()


def test_private_temp_folder_is_removed(tmp_path: Path) -> None:
    store = CappedKeyframeStore(max_in_ram=2)  # no spill dir: a private temporary one
    for i in range(3):
        store.add(kf(i))
    path = store.spill.path
    assert path.is_dir() and list(path.glob("kf-0.*"))
    del store  # garbage collection removes it too (and so does interpreter exit)
    assert not path.exists()


def test_stale_folders_are_swept_live_ones_kept(tmp_path: Path) -> None:
    live = SpillFolder(tmp_path)
    dead = tmp_path / "store-dead"
    dead.mkdir()
    (dead / "lock").touch()  # nobody holds its lock: its process died (SIGKILL)
    (dead / "kf-1.rgb.npy").write_bytes(b"x")
    other = SpillFolder(tmp_path)
    assert not dead.exists() and live.path.is_dir() and other.path.is_dir()
    fd = os.open(live.path / "lock", os.O_RDWR)
    with pytest.raises(BlockingIOError):  # the live store holds its lock
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(fd)
    assert sweep_stale(tmp_path) == []
    live.close()
    other.close()
    assert list(tmp_path.iterdir()) == []


def test_trainer_draws_rays_from_spilled_keyframes(tmp_path: Path) -> None:
    """Two keyframes looking opposite ways; the older one is spilled. Its fields become
    trainable once it is read back, and a training step touches them."""
    frames = box_room_keyframes(8, width=40, height=30)
    pair = [frames[0], frames[4]]
    map_cfg = MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"))
    bank, anchors, _ = build_map(map_cfg, pair, torch.device("cpu"))
    store = CappedKeyframeStore(max_in_ram=2, spill_dir=tmp_path)  # 1 resident, 1 read-back
    for f in pair:
        store.add(f)
    assert store.slot_ids(store.slots()).tolist() == [4]
    n = int(bank.alive.sum())
    trainer = Trainer(bank, map_cfg, TrainingConfig(fields_per_step=n, rays_per_field=16))

    def trainable() -> set[int]:
        batch = trainer.sample(store)
        return set(batch.field_ids[batch.field_valid].tolist())

    resident_only = trainable()
    assert store.read_back_step() == 1 and store.slot_ids(store.slots()).tolist() == [0, 4]
    with_spilled = trainable()
    only_spilled = with_spilled - resident_only
    assert resident_only < with_spilled and only_spilled
    report = trainer.step(store)
    assert only_spilled & set(report.touched_field_ids)
    del anchors


def test_visibility_over_all_keyframes_matches_an_uncapped_store(tmp_path: Path) -> None:
    """Mesh culling asks every keyframe, spilled ones through their memory maps."""
    from ngm_service.queries.visibility import seen_mask

    frames = box_room_keyframes(8, width=40, height=30)
    stores = [CappedKeyframeStore(max_in_ram=2, spill_dir=tmp_path), KeyframeStore()]
    for store in stores:
        for f in frames:
            store.add(f)
    assert stores[0].stats().keyframes_spilled == 7
    p_W = (
        torch.rand(4000, 3, generator=torch.Generator().manual_seed(0)) * torch.tensor([5, 4, 3.5])
        - 0.5
    )
    masks = []
    for store in stores:
        slots = store.all_slots()
        masks.append(
            seen_mask(
                p_W,
                store.poses_W_C(slots),
                store.intrinsics(slots),
                store.image_hw,
                lambda k, v, u, s=store, sl=slots: s.depth_at(sl[k], v, u),
                0.05,
            )
        )
    assert torch.equal(masks[0], masks[1]) and 0 < int(masks[0].sum()) < len(p_W)
