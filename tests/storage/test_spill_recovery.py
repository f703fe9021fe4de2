"""A RAM-capped map through the engine: checkpoint on stop, restart, log-tail replay after a
crash; spill files of dead runs are swept and never read as state."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngm_service.engine import GetStatus, IngestKeyframe, MappingEngine
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.storage.config import StorageConfig
from ngm_service.storage.keyframes import KeyframeStore
from ngm_service.training.bench_step import box_room_keyframes
from ngm_service.training.config import TrainingConfig

FRAMES = box_room_keyframes(8, width=40, height=30)


def _engine(data_dir: Path, checkpoint_on_shutdown: bool = True) -> tuple[Mapper, MappingEngine]:
    mapper = Mapper(
        MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off")),
        TrainingConfig(fields_per_step=2, rays_per_field=16),
        QueryConfig(mesh_min_iterations=0),
        StorageConfig(data_dir=data_dir, max_keyframes_in_ram=3, read_back_keyframes=1),
    )
    cfg = EngineConfig(mode="lockstep", checkpoint_on_shutdown=checkpoint_on_shutdown)
    return mapper, MappingEngine(mapper, cfg, iterations_per_frame=1, data_dir=data_dir)


def _assert_images(mapper: Mapper, n: int) -> None:
    plain = KeyframeStore()
    for f in FRAMES[:n]:
        plain.add(f)
    assert mapper.store.ids() == list(range(n))
    for f in FRAMES[:n]:
        np.testing.assert_array_equal(mapper.store.rgb_image(f.keyframe_id), f.rgb)
        got = mapper.store.depth_image(f.keyframe_id)
        assert got.tobytes() == plain.depth_image(f.keyframe_id).tobytes()


def test_capped_map_survives_restart_and_crash(tmp_path: Path) -> None:
    data = tmp_path / "data"
    first, engine = _engine(data)
    engine.recover()
    engine.start()
    for f in FRAMES[:5]:
        engine.call(IngestKeyframe(f), 60.0)
    st = engine.call(GetStatus(), 10.0).map
    assert (st.keyframes, st.keyframes_in_ram, st.keyframes_spilled) == (5, 2, 3)
    assert st.keyframe_spill_mb > 0 and first.store.spill.path.parent == data / "spill"
    engine.stop()  # writes a checkpoint holding every image, spilled ones too
    first.store.close()  # what process exit does

    killed = data / "spill" / "store-killed"  # left by a SIGKILLed run: unlocked
    killed.mkdir()
    (killed / "lock").touch()
    (killed / "kf-0.rgb.npy").write_bytes(b"garbage")
    second, engine = _engine(data, checkpoint_on_shutdown=False)
    assert not killed.exists()
    assert engine.recover() == 0  # all of it from the checkpoint
    st = second.status()
    assert (st.keyframes, st.keyframes_in_ram, st.keyframes_spilled) == (5, 2, 3)
    _assert_images(second, 5)
    engine.start()
    for f in FRAMES[5:7]:
        engine.call(IngestKeyframe(f), 60.0)
    engine.stop()  # no checkpoint: the two keyframes are only in the log ("crash")
    second.store.close()

    third, engine = _engine(data)
    assert engine.recover() == 2
    st = third.status()
    assert (st.keyframes, st.keyframes_in_ram, st.keyframes_spilled) == (7, 2, 5)
    _assert_images(third, 7)
    assert third.train_step().touched_field_ids
    assert [p.name for p in (data / "spill").iterdir()] == [third.store.spill.path.name]


def test_service_status_reports_the_spill(make_service, zrouter: str, frames, tmp_path) -> None:
    """A capped service over Zenoh: the keyframe store's RAM stays bounded, the spill size is
    in ``StatusReply.memory`` and the files are under ``<data-dir>/spill``."""
    from ngm_client import NgmClient

    per_kf_mb = 64 * 48 * 5 / 2**20
    svc = make_service(
        engine={"mode": "lockstep"},
        storage={"data_dir": str(tmp_path), "keyframe_ram_mb": 3.5 * per_kf_mb},
    )
    with NgmClient.connect(zrouter, timeout_s=30.0) as ngm:
        ngm.wait_until_ready(30.0)
        for i, f in enumerate(frames):
            ngm.add_keyframe(i, f.rgb, f.depth_m, f.intrinsics, f.T_W_C, timestamp_s=float(i))
        st = ngm.status()
    assert st.keyframes == len(frames) == 6
    assert st.memory["keyframe_store"] < 3.5 * per_kf_mb + 0.01  # 3 image rows + per-slot data
    assert st.memory["keyframe_spill"] >= 4 * per_kf_mb  # 2 resident, 4 spilled
    m = svc.engine.call(GetStatus(), 10.0).map
    assert (m.keyframes_in_ram, m.keyframes_spilled) == (2, 4)
    (folder,) = (tmp_path / "spill").iterdir()
    assert len(list(folder.glob("kf-*.npy"))) == 8
