"""Recovery: checkpoint plus log tail, fallbacks, and no acknowledged record lost to SIGKILL."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import torch

from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe
from ngm_service.storage.checkpoint import save_checkpoint
from ngm_service.storage.recovery import checkpoint_dir, recover, wal_dir
from ngm_service.storage.wal import WriteAheadLog


def make_keyframe(keyframe_id: int, size: int = 8) -> Keyframe:
    """A small keyframe whose content depends on its id."""
    rng = np.random.default_rng(keyframe_id)
    return Keyframe(
        keyframe_id,
        float(keyframe_id),
        rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        (rng.integers(0, 5000, (size, size)) / np.float32(1000)).astype(np.float32),
        Intrinsics(100.0, 100.0, 3.5, 3.5, size, size),
        np.eye(4),
    )


def checkpoint(data_dir: Path, log: WriteAheadLog, value: float) -> None:
    """What the engine does: capture the state and the log position with no append between."""
    save_checkpoint(
        checkpoint_dir(data_dir),
        {"w": torch.tensor([value])},
        wal_position=log.position(),
        config_hash="h",
        schema_version=1,
    )


def ids(records: list) -> list[object]:
    """Keyframe ids, and ``g<seq>`` for graph updates, in order."""
    return [r.value.keyframe_id if r.kind == "keyframe" else f"g{r.value.seq}" for r in records]


def test_empty_data_dir_recovers_nothing(tmp_path: Path) -> None:
    state = recover(tmp_path / "new")
    assert (state.checkpoint_state, state.meta, state.tail_records, state.warnings) == (
        None,
        None,
        [],
        [],
    )


def test_checkpoint_plus_tail(tmp_path: Path) -> None:
    with WriteAheadLog(wal_dir(tmp_path), segment_max_bytes=1_000) as log:
        for i in range(3):
            log.append_keyframe(make_keyframe(i))
        checkpoint(tmp_path, log, 1.0)
        log.append_graph(GraphUpdate(1, {0: np.eye(4)}))
        log.append_keyframe(make_keyframe(3))
        state = recover(tmp_path, wal=log)
        covered = list(log.replay(before=state.covered_until))
    assert state.checkpoint_state is not None and float(state.checkpoint_state["w"][0]) == 1.0
    assert ids(state.tail_records) == ["g1", 3] and state.warnings == []
    assert state.wal_end == state.tail_records[-1].end
    assert ids(covered) == [0, 1, 2]


def test_damaged_newest_checkpoint_falls_back_and_replays_more(tmp_path: Path) -> None:
    with WriteAheadLog(wal_dir(tmp_path)) as log:
        log.append_keyframe(make_keyframe(0))
        checkpoint(tmp_path, log, 1.0)
        log.append_keyframe(make_keyframe(1))
        checkpoint(tmp_path, log, 2.0)
        log.append_keyframe(make_keyframe(2))
    newest = sorted(checkpoint_dir(tmp_path).glob("ckpt-*"))[-1]
    os.truncate(newest, newest.stat().st_size - 1)
    state = recover(tmp_path)
    assert state.checkpoint_state is not None and float(state.checkpoint_state["w"][0]) == 1.0
    assert ids(state.tail_records) == [1, 2] and len(state.warnings) == 1


def test_torn_log_tail_is_reported_and_cut(tmp_path: Path) -> None:
    with WriteAheadLog(wal_dir(tmp_path)) as log:
        log.append_keyframe(make_keyframe(0))
        last = log.append_keyframe(make_keyframe(1))
    segment = next(wal_dir(tmp_path).glob("wal-*.log"))
    os.truncate(segment, last.offset + 20)
    state = recover(tmp_path)
    assert ids(state.tail_records) == [0] and "truncated record" in state.warnings[0]
    assert segment.stat().st_size == last.offset
    assert recover(tmp_path).warnings == []


def test_compacting_past_the_loaded_checkpoint_is_warned_about(tmp_path: Path) -> None:
    with WriteAheadLog(wal_dir(tmp_path), segment_max_bytes=1) as log:
        log.append_keyframe(make_keyframe(0))
        checkpoint(tmp_path, log, 1.0)
        for i in (1, 2):
            log.append_keyframe(make_keyframe(i))
        log.compact(log.position())
    state = recover(tmp_path)
    assert "are gone" in state.warnings[0] and ids(state.tail_records) == [2]


_CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe
    from ngm_service.storage.wal import WriteAheadLog

    directory, first = sys.argv[1], int(sys.argv[2])
    rng = np.random.default_rng(first)
    log = WriteAheadLog(directory, segment_max_bytes=300_000)
    log.truncate_corrupt_tail()  # what start-up does after recovery
    print("ready", flush=True)
    for i in range(first, first + 100_000):
        rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
        depth = (rng.integers(0, 9000, (120, 160)) / np.float32(1000)).astype(np.float32)
        camera = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
        log.append_keyframe(Keyframe(i, float(i), rgb, depth, camera, np.eye(4)))
        print(i, flush=True)  # acknowledged: only after append returned
        if i % 3 == 0:
            log.append_graph(GraphUpdate(i, {i: np.eye(4)}))
            print(f"g{i}", flush=True)
    """
)


def test_sigkill_during_ingest_loses_no_acknowledged_record(tmp_path: Path) -> None:
    rng = random.Random(4)
    acknowledged: set[str] = set()
    for cycle in range(5):
        child = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(wal_dir(tmp_path)), str(cycle * 10_000)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.05, 0.6))
        os.kill(child.pid, signal.SIGKILL)
        output, _ = child.communicate(timeout=30)
        assert child.returncode == -signal.SIGKILL
        acknowledged |= set(output.split())
        replayed = {str(i) for i in ids(recover(tmp_path, repair=False).tail_records)}
        assert acknowledged <= replayed, f"cycle {cycle} lost {sorted(acknowledged - replayed)}"
    assert len(acknowledged) > 10  # the children really ingested
