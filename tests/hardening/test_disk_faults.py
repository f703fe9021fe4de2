"""Disk faults (issue 15 item 2), through the real service over Zenoh on loopback.

- **ENOSPC**: the data dir fills up (every ``os.write`` / ``os.fsync`` on a file under it fails
  with ENOSPC, the way a full disk answers): a keyframe is refused with STORAGE_FAILED naming
  the log and the reason, and not acknowledged; a save fails the same way and leaves the older
  checkpoint; SDF and status keep answering throughout; once space is back the same keyframe
  is stored, and a restart finds every acknowledged keyframe.
- **Corrupt checkpoint**: the newest checkpoint torn (truncated) or bit-flipped: the service
  starts from the previous checkpoint plus the write-ahead log, warns naming the file, and
  has every acknowledged keyframe (a resend is a duplicate).
"""

from __future__ import annotations

import errno
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmStorageFailed
from tests.hardening.load_probe import wait_for

ENGINE = {"mode": "continuous", "ack": "accepted", "checkpoint_on_shutdown": False}


@contextmanager
def full_disk(root: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """While open, writes and fsyncs of files under ``root`` fail with ENOSPC; yields the
    paths that were refused."""
    real_write, real_fsync = os.write, os.fsync
    refused: list[str] = []

    def under_root(fd: int) -> bool:
        try:
            path = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            return False
        if path.startswith(str(root)):
            refused.append(path)
            return True
        return False

    def write(fd: int, data: Any) -> int:
        if under_root(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    def fsync(fd: Any) -> None:
        fileno = fd if isinstance(fd, int) else fd.fileno()
        if under_root(fileno):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    with monkeypatch.context() as patch:
        patch.setattr(os, "write", write)
        patch.setattr(os, "fsync", fsync)
        yield refused


def _send(ngm: NgmClient, kid: int, frames: list[Any]) -> Any:
    f = frames[kid % len(frames)]
    return ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)


@pytest.fixture
def client(zrouter: str) -> Iterator[NgmClient]:
    # one attempt per call: the test sees each refusal instead of the client's retries
    ngm = NgmClient.connect(zrouter, timeout_s=30.0, ingest_retries=1)
    yield ngm
    ngm.close()


@pytest.mark.timeout(180)
def test_enospc_refuses_keyframes_and_saves_then_resumes(
    make_service: Any, client: NgmClient, frames: list[Any], tmp_path: Path, monkeypatch: Any
) -> None:
    data = tmp_path / "data"
    svc = make_service(engine=ENGINE, storage={"data_dir": str(data)})
    client.wait_until_ready(30.0)
    for kid in range(3):
        assert not _send(client, kid, frames).duplicate
    wait_for(lambda: client.status().keyframes == 3, 30.0, "the keyframes to be stored")
    first_checkpoint = data / "checkpoints" / client.save().detail  # a name, not a path
    probe = np.array([[0.0, 0.0, 1.0], [0.5, 0.2, 2.0]], np.float32)

    with full_disk(data, monkeypatch) as refused:
        for kid in (3, 4):
            with pytest.raises(NgmStorageFailed, match=r"keyframe not stored.*ENOSPC"):
                _send(client, kid, frames)
        with pytest.raises(NgmStorageFailed, match=r"checkpoint not written.*ENOSPC"):
            client.save()
        assert client.sdf(probe).sdf_m.shape == (2,)  # queries go on
        assert client.status().keyframes == 3
        assert any("wal" in p for p in refused) and any("ckpt" in p for p in refused)
    assert first_checkpoint.is_file()
    assert not list(first_checkpoint.parent.glob(".ckpt-*.tmp")), "partial checkpoint left"

    for kid in (3, 4):  # space is back: the refused keyframes are stored now, once
        assert not _send(client, kid, frames).duplicate
    wait_for(lambda: client.status().keyframes == 5, 30.0, "the keyframes to be stored")
    assert _send(client, 3, frames).duplicate
    svc.close()

    make_service(engine=ENGINE, storage={"data_dir": str(data)})
    client.wait_until_ready(30.0)
    assert client.status().keyframes == 5
    assert all(_send(client, kid, frames).duplicate for kid in range(5))


def _tear(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_bit(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) * 3 // 4] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.timeout(180)
@pytest.mark.parametrize("damage", [_tear, _flip_bit], ids=["torn", "bit_flip"])
def test_corrupt_checkpoint_starts_from_the_previous_plus_the_log(
    make_service: Any,
    client: NgmClient,
    frames: list[Any],
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    damage: Any,
) -> None:
    data = tmp_path / "data"
    svc = make_service(engine=ENGINE, storage={"data_dir": str(data)})
    client.wait_until_ready(30.0)
    for kid in range(6):
        assert not _send(client, kid, frames).duplicate
        if kid in (1, 3):
            wait_for(
                lambda n=kid + 1: client.status().keyframes == n, 30.0, "the keyframes to be stored"
            )
            client.save()
    wait_for(lambda: client.status().keyframes == 6, 30.0, "the keyframes to be stored")
    svc.close()
    checkpoints = sorted((data / "checkpoints").glob("ckpt-*.ngmc"))
    assert len(checkpoints) == 2
    damage(checkpoints[-1])

    with caplog.at_level(logging.WARNING):
        make_service(engine=ENGINE, storage={"data_dir": str(data)})
    client.wait_until_ready(30.0)
    warned = [r.getMessage() for r in caplog.records if checkpoints[-1].name in r.getMessage()]
    assert warned, "no warning names the damaged checkpoint"
    assert client.status().keyframes == 6
    assert all(_send(client, kid, frames).duplicate for kid in range(6))
