"""The data dir holds camera images: folders the service creates are 0700, its files 0600,
whatever the umask (issue: WAL files were 0644 and checkpoints followed the umask)."""

from __future__ import annotations

import logging
import os
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from ngm_service.engine import GetStatus, IngestKeyframe, MappingEngine, SaveMap
from ngm_service.engine.config import EngineConfig
from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.storage.checkpoint import save_checkpoint
from ngm_service.storage.config import StorageConfig
from ngm_service.storage.data_dir import check_data_dir, open_private, private_dir
from ngm_service.storage.spill import SpillFolder
from ngm_service.storage.wal import WriteAheadLog
from ngm_service.training.bench_step import box_room_keyframes
from ngm_service.training.config import TrainingConfig

FRAMES = box_room_keyframes(5, width=40, height=30)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def open_umask() -> Iterator[None]:
    """The common default umask (0022): without care files come out world-readable."""
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def _assert_private_tree(root: Path) -> list[Path]:
    files = []
    for path in [root, *root.rglob("*")]:
        if path.is_dir():
            assert _mode(path) == 0o700, f"{path}: {_mode(path):04o}"
        else:
            assert _mode(path) == 0o600, f"{path}: {_mode(path):04o}"
            files.append(path)
    return files


@pytest.mark.timeout(180)
def test_service_writes_wal_checkpoints_and_spill_private(tmp_path: Path, open_umask) -> None:
    data = tmp_path / "data"
    mapper = Mapper(
        MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off")),
        TrainingConfig(fields_per_step=2, rays_per_field=16),
        QueryConfig(mesh_min_iterations=0),
        StorageConfig(data_dir=data, max_keyframes_in_ram=2, read_back_keyframes=1),
    )
    engine = MappingEngine(
        mapper, EngineConfig(mode="lockstep"), iterations_per_frame=1, data_dir=data
    )
    engine.recover()
    engine.start()
    try:
        for frame in FRAMES:
            engine.call(IngestKeyframe(frame), 60.0)
        assert engine.call(GetStatus(), 10.0).map.keyframes_spilled > 0
        engine.call(SaveMap(), 60.0)
        files = _assert_private_tree(data)
    finally:
        engine.stop()
        mapper.store.close()
    names = {p.relative_to(data).parts[0] for p in files}
    assert {"wal", "checkpoints", "spill"} <= names, names
    assert any(p.suffix == ".npy" for p in files), "no spill file was checked"
    assert any(p.suffix == ".ngmc" for p in files), "no checkpoint was checked"


def test_wal_segments_and_lock_are_0600(tmp_path: Path, open_umask) -> None:
    wal = WriteAheadLog(tmp_path / "data" / "wal")
    wal.append_keyframe(FRAMES[0])
    wal.close()
    files = _assert_private_tree(tmp_path / "data")
    assert {p.name for p in files} >= {"wal.lock"} and len(files) >= 2


def test_checkpoint_is_0600_in_a_0700_folder(tmp_path: Path, open_umask) -> None:
    folder = tmp_path / "data" / "checkpoints"
    folder.mkdir(parents=True, mode=0o755)  # left by an older version
    folder.chmod(0o755)
    path = save_checkpoint(
        folder, {"x": torch.zeros(3)}, wal_position=None, config_hash="h", schema_version=1
    )
    assert _mode(path) == 0o600 and _mode(folder) == 0o700


def test_spill_files_are_0600(tmp_path: Path, open_umask) -> None:
    spill = SpillFolder(tmp_path / "data" / "spill")
    try:
        spill.write(0, np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5), np.int16))
        files = _assert_private_tree(tmp_path / "data")
        assert sum(p.suffix == ".npy" for p in files) == 2
        np.testing.assert_array_equal(spill.read(0)[0], np.zeros((4, 5, 3), np.uint8))
    finally:
        spill.close()


def test_private_helpers(tmp_path: Path, open_umask) -> None:
    made = private_dir(tmp_path / "a" / "b")
    assert _mode(tmp_path / "a") == 0o700 and _mode(made) == 0o700
    loose = tmp_path / "loose"
    loose.write_bytes(b"old")
    loose.chmod(0o644)
    with open_private(loose) as file:
        file.write(b"new")
    assert loose.read_bytes() == b"new" and _mode(loose) == 0o600
    with pytest.raises(ValueError):
        open_private(tmp_path / "r", "rb")


def test_data_dir_created_0700_and_a_shared_one_warned(
    tmp_path: Path, open_umask, caplog: pytest.LogCaptureFixture
) -> None:
    assert _mode(check_data_dir(tmp_path / "new")) == 0o700
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    shared.chmod(0o755)
    with caplog.at_level(logging.WARNING, "ngm_service.storage.data_dir"):
        check_data_dir(shared)
    assert _mode(shared) == 0o755, "a data dir that existed is not changed"
    assert f"chmod 700 {shared}" in caplog.text
