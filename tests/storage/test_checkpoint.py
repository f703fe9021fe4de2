"""Checkpoints: round trip, atomic replacement, fallback past damaged files, retention."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from ngm_service.storage import checkpoint as checkpoint_module
from ngm_service.storage.checkpoint import (
    config_hash,
    list_checkpoints,
    load_latest_checkpoint,
    oldest_retained_position,
    read_checkpoint,
    save_checkpoint,
)
from ngm_service.storage.wal import Position


def make_state(value: float) -> dict[str, object]:
    """A map-like state dict: tensors, nested containers, primitives."""
    return {
        "fields": {"params": torch.full((4, 3), value), "ids": torch.arange(4)},
        "optimizer": {"step": 12, "lr": 1e-3, "moments": [torch.zeros(2), torch.ones(2)]},
        "anchors": torch.eye(4, dtype=torch.float64),
        "name": "map",
    }


def save(directory: Path, value: float, segment: int = 1, **kwargs: int) -> Path:
    """Save `make_state(value)` with a recognisable log position."""
    return save_checkpoint(
        directory,
        make_state(value),
        wal_position=Position(segment, 16 * segment),
        config_hash="abc",
        schema_version=2,
        **kwargs,
    )


def loaded_value(directory: Path) -> float:
    """Which `make_state` the latest valid checkpoint holds."""
    loaded = load_latest_checkpoint(directory)
    assert loaded is not None
    return float(loaded[0]["fields"]["params"][0, 0])


def test_state_and_metadata_round_trip(tmp_path: Path) -> None:
    path = save(tmp_path, 1.5, segment=3)
    loaded = load_latest_checkpoint(tmp_path)
    assert loaded is not None
    state, meta = loaded
    want = make_state(1.5)
    assert torch.equal(state["fields"]["params"], want["fields"]["params"])
    assert state["anchors"].dtype == torch.float64 and state["optimizer"]["step"] == 12
    assert (meta.path, meta.sequence, meta.schema_version, meta.config_hash) == (path, 1, 2, "abc")
    assert meta.wal_position == Position(3, 48)
    assert path.read_bytes().startswith(b"NGM-CKPT v1\n")


def test_config_hash_is_canonical(tmp_path: Path) -> None:
    one = config_hash({"b": [1, 2.5], "a": {"y": None, "x": "s"}, "p": tmp_path})
    assert one == config_hash({"p": tmp_path, "a": {"x": "s", "y": None}, "b": [1, 2.5]})
    assert one != config_hash({"b": [1, 2.5], "a": {"y": None, "x": "t"}, "p": tmp_path})
    assert len(one) == 64 and int(one, 16) >= 0
    with pytest.raises(TypeError):
        config_hash({"x": object()})


def test_newest_damaged_checkpoint_falls_back_to_the_previous(tmp_path: Path) -> None:
    save(tmp_path, 1.0)
    newest = save(tmp_path, 2.0)
    data = bytearray(newest.read_bytes())
    data[-3] ^= 0x01  # one bit in the payload
    newest.write_bytes(bytes(data))
    warnings: list[str] = []
    loaded = load_latest_checkpoint(tmp_path, warnings=warnings)
    assert loaded is not None and loaded[1].sequence == 1
    assert "checksum" in warnings[0]
    for size in (len(data) - 1, 30, 5, 0):  # truncated at any point: skipped too
        os.truncate(newest, size)
        assert loaded_value(tmp_path) == 1.0


def test_leftover_temp_and_foreign_files_are_never_loaded(tmp_path: Path) -> None:
    save(tmp_path, 1.0)
    (tmp_path / ".ckpt-000002.tmp").write_bytes(b"NGM-CKPT v1\n half written")
    (tmp_path / "ckpt-000003.ngmc").write_bytes(b"garbage")
    (tmp_path / "notes.txt").write_text("x")
    assert loaded_value(tmp_path) == 1.0
    save(tmp_path, 4.0)  # a later save clears the stale temp file and numbers past everything
    assert not list(tmp_path.glob(".ckpt-*.tmp"))
    assert loaded_value(tmp_path) == 4.0 and (tmp_path / "ckpt-000004.ngmc").exists()


def test_a_crash_before_the_rename_leaves_the_previous_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    save(tmp_path, 1.0)

    def crash(src: object, dst: object) -> None:
        raise OSError("killed before rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="killed"):
        save(tmp_path, 2.0)
    monkeypatch.undo()
    assert loaded_value(tmp_path) == 1.0 and len(list_checkpoints(tmp_path)) == 1


def test_file_is_fsynced_before_the_rename_and_the_folder_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append("fsync-dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "fsync-file")
        real_fsync(fd)

    def replace(src: str | Path, dst: str | Path) -> None:
        events.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    save(tmp_path, 1.0)
    assert events[:3] == ["fsync-file", "replace", "fsync-dir"]


def test_only_the_newest_checkpoints_are_kept(tmp_path: Path) -> None:
    for i in range(5):
        save(tmp_path, float(i), segment=i + 1)
    assert sorted(p.name for p in tmp_path.glob("ckpt-*")) == [
        "ckpt-000003.ngmc",
        "ckpt-000004.ngmc",
        "ckpt-000005.ngmc",
    ]
    assert oldest_retained_position(tmp_path) == Position(3, 48)
    save(tmp_path, 9.0, segment=9, keep=1)
    assert [m.sequence for m in list_checkpoints(tmp_path)] == [6]


def test_missing_empty_or_all_invalid_folders_give_none(tmp_path: Path) -> None:
    assert load_latest_checkpoint(tmp_path / "missing") is None
    assert load_latest_checkpoint(tmp_path) is None
    (tmp_path / "ckpt-000001.ngmc").write_bytes(b"NGM-CKPT v1\n\xff\xff\xff\xff")
    assert load_latest_checkpoint(tmp_path) is None
    assert oldest_retained_position(tmp_path) is None


def test_a_newer_format_version_is_skipped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    save(tmp_path, 1.0)
    monkeypatch.setattr(checkpoint_module, "FORMAT_VERSION", 2)
    save(tmp_path, 2.0)
    monkeypatch.undo()
    assert loaded_value(tmp_path) == 1.0


def test_payloads_are_loaded_without_running_pickled_code(tmp_path: Path) -> None:
    path = save_checkpoint(
        tmp_path, {"evil": Position(1, 2)}, wal_position=None, config_hash="", schema_version=1
    )
    with pytest.raises(checkpoint_module.CheckpointError, match="does not load"):
        read_checkpoint(path)  # weights_only refuses arbitrary classes
