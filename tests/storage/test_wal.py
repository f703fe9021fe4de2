"""Write-ahead log: exact round trips, fsync before return, damage detection, segments."""

from __future__ import annotations

import itertools
import logging
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe
from ngm_service.storage import wal as wal_module
from ngm_service.storage.wal import (
    RECORD_HEADER,
    RECORD_MAGIC,
    SEGMENT_HEADER,
    Position,
    WalError,
    WriteAheadLog,
)


def make_keyframe(keyframe_id: int, *, height: int = 6, width: int = 8, seed: int = 0) -> Keyframe:
    """A keyframe with random colour, mm-quantised depth and a random pose."""
    rng = np.random.default_rng(seed + keyframe_id)
    depth_m = (rng.integers(0, 8000, (height, width)) / np.float32(1000)).astype(np.float32)
    pose = np.eye(4)
    pose[:3] = rng.standard_normal((3, 4))
    return Keyframe(
        keyframe_id,
        0.1 * keyframe_id + 1e-9,
        rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        depth_m,
        Intrinsics(500.25, 501.5, (width - 1) / 2, (height - 1) / 2, width, height),
        pose,
    )


def assert_same_keyframe(got: Keyframe, want: Keyframe) -> None:
    """Bit-exact equality of every field."""
    assert (got.keyframe_id, got.timestamp_s, got.intrinsics) == (
        want.keyframe_id,
        want.timestamp_s,
        want.intrinsics,
    )
    assert got.rgb.dtype == np.uint8 and np.array_equal(got.rgb, want.rgb)
    assert got.depth_m.dtype == np.float32
    assert np.array_equal(got.depth_m.view(np.uint32), want.depth_m.view(np.uint32))
    assert got.T_W_C.dtype == np.float64 and np.array_equal(got.T_W_C, want.T_W_C)


def segment_files(directory: Path) -> list[Path]:
    """Segment files, oldest first."""
    return sorted(directory.glob("wal-*.log"))


def test_keyframes_round_trip_exactly(tmp_path: Path) -> None:
    odd = make_keyframe(2, height=48, width=64)
    odd.depth_m[0, :7] = [np.nan, np.inf, -0.0, 1e-40, 1.2345678, -3.0, 3e38]  # not uint16-exact
    tiny = make_keyframe(3, height=1, width=1)
    numpy_camera = Intrinsics(*(np.float32(v) for v in (1.5, 2.5, 0.0, 0.0)), np.int64(1), 1)
    tiny = Keyframe(np.int64(3), np.float64(0.5), tiny.rgb, tiny.depth_m, numpy_camera, tiny.T_W_C)
    wants = [make_keyframe(1, height=48, width=64), odd, tiny]
    with WriteAheadLog(tmp_path) as log:
        starts = [log.append_keyframe(kf) for kf in wants]
        records = list(log.replay())
    assert [r.position for r in records] == starts
    assert all(r.kind == "keyframe" for r in records)
    for record, want in zip(records, wants, strict=True):
        assert_same_keyframe(record.value, want)
    assert log.last_replay is not None and log.last_replay.warnings == []


def test_graph_updates_round_trip_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    update = GraphUpdate(
        7, {5: rng.standard_normal((4, 4)), 2: np.eye(4)}, (9, 11), ((2, 5, "loop"), (5, 6, "odom"))
    )
    empty = GraphUpdate(8, {})
    with WriteAheadLog(tmp_path) as log:
        log.append_graph(update)
        log.append_graph(empty)
        got, got_empty = (r.value for r in log.replay())
    assert isinstance(got, GraphUpdate) and isinstance(got_empty, GraphUpdate)
    assert (got.seq, got.removed, got.edges) == (7, (9, 11), ((2, 5, "loop"), (5, 6, "odom")))
    assert sorted(got.poses_W_C) == [2, 5]
    assert all(np.array_equal(got.poses_W_C[i], update.poses_W_C[i]) for i in (2, 5))
    assert (got_empty.seq, got_empty.poses_W_C, got_empty.removed, got_empty.edges) == (
        8,
        {},
        (),
        (),
    )


def test_wrong_dtypes_are_refused_before_anything_is_written(tmp_path: Path) -> None:
    good = make_keyframe(1)
    bad = Keyframe(1, 0.0, good.rgb, good.depth_m.astype(np.float64), good.intrinsics, good.T_W_C)
    with WriteAheadLog(tmp_path) as log, pytest.raises(ValueError, match="float32"):
        log.append_keyframe(bad)
    assert segment_files(tmp_path) == []


def test_append_returns_only_after_fsync_of_the_whole_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events: list[tuple[str, int, int]] = []
    real_fsync, real_write = os.fsync, os.write

    def fsync(fd: int) -> None:
        events.append(("fsync", fd, os.fstat(fd).st_size))
        real_fsync(fd)

    def write(fd: int, data: bytes) -> int:
        events.append(("write", fd, len(data)))
        return real_write(fd, data)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "write", write)
    with WriteAheadLog(tmp_path) as log:
        for keyframe_id in range(3):
            events.clear()
            log.append_keyframe(make_keyframe(keyframe_id, height=32, width=32))
            segment = segment_files(tmp_path)[-1]
            kind, fd, size_at_fsync = events[-1]
            # the last thing before returning is an fsync of the segment, after every byte
            assert kind == "fsync" and size_at_fsync == segment.stat().st_size
            assert os.path.samefile(f"/proc/self/fd/{fd}", segment)
        log.append_graph(GraphUpdate(1, {0: np.eye(4)}))
        assert events[-1][0] == "fsync"


def test_after_a_failed_write_later_appends_go_to_a_new_segment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_write = os.write

    def disk_full(fd: int, data: bytes) -> int:
        real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(28, "No space left on device")

    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(0))
        monkeypatch.setattr(os, "write", disk_full)
        with pytest.raises(OSError, match="No space"):
            log.append_keyframe(make_keyframe(1))
        monkeypatch.undo()
        log.append_keyframe(make_keyframe(2))
        assert [r.value.keyframe_id for r in log.replay()] == [0, 2]
    assert len(segment_files(tmp_path)) == 2


def test_truncation_at_every_byte_of_the_last_record_keeps_the_earlier_ones(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    wants = [make_keyframe(i, height=4, width=4) for i in range(3)]
    with WriteAheadLog(tmp_path) as log:
        starts = [log.append_keyframe(kf) for kf in wants]
    segment = segment_files(tmp_path)[0]
    last_start = starts[-1].offset
    for cut in range(segment.stat().st_size - 1, last_start - 1, -1):
        os.truncate(segment, cut)
        caplog.clear()
        log = WriteAheadLog(tmp_path)
        with caplog.at_level(logging.WARNING):
            records = list(log.replay())
        assert [r.value.keyframe_id for r in records] == [0, 1]
        report = log.last_replay
        assert report is not None and report.end == Position(1, last_start)
        if cut > last_start:
            assert report.damaged == [Position(1, last_start)] and len(report.warnings) == 1
            assert "write-ahead log" in caplog.text
        else:
            assert report.damaged == [] and caplog.text == ""


def test_every_flipped_byte_of_a_record_is_detected(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(0, height=2, width=2))
        last = log.append_graph(GraphUpdate(3, {1: np.eye(4)}, (2,)))
    segment = segment_files(tmp_path)[0]
    pristine = segment.read_bytes()
    for offset in range(last.offset, len(pristine)):
        damaged = bytearray(pristine)
        damaged[offset] ^= 0x40
        segment.write_bytes(bytes(damaged))
        log = WriteAheadLog(tmp_path)
        assert [r.kind for r in log.replay()] == ["keyframe"], offset
        assert log.last_replay is not None and log.last_replay.damaged == [last]


def test_damage_in_an_old_segment_skips_only_the_rest_of_that_segment(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path, segment_max_bytes=1) as log:  # one record per segment
        for keyframe_id in range(3):
            log.append_keyframe(make_keyframe(keyframe_id))
    first = segment_files(tmp_path)[0]
    data = bytearray(first.read_bytes())
    data[-1] ^= 0xFF
    first.write_bytes(bytes(data))
    log = WriteAheadLog(tmp_path)
    assert [r.value.keyframe_id for r in log.replay()] == [1, 2]
    assert log.last_replay is not None and log.last_replay.damaged == [Position(1, 16)]


def test_appends_after_truncate_corrupt_tail_are_readable(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        for keyframe_id in range(3):
            log.append_keyframe(make_keyframe(keyframe_id))
    with open(segment_files(tmp_path)[0], "ab") as file:
        file.write(RECORD_MAGIC + b"\x01\x01torn")
    with WriteAheadLog(tmp_path) as log:
        assert log.truncate_corrupt_tail() == 10
        assert log.scan().damaged == []
        log.append_keyframe(make_keyframe(3))
        log.append_graph(GraphUpdate(1, {3: np.eye(4)}))
    log = WriteAheadLog(tmp_path)
    assert [r.kind for r in log.replay()] == ["keyframe"] * 4 + ["graph"]
    assert log.last_replay is not None and log.last_replay.warnings == []


def test_a_new_process_appends_to_a_fresh_segment_even_without_truncation(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(0))
    with open(segment_files(tmp_path)[0], "ab") as file:
        file.write(b"\x00" * 7)  # a torn tail left by a crash
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(1))
    log = WriteAheadLog(tmp_path)
    assert [r.value.keyframe_id for r in log.replay()] == [0, 1]
    assert log.last_replay is not None and len(log.last_replay.warnings) == 1


def test_segments_roll_over_and_replay_in_order(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path, segment_max_bytes=2_000) as log:
        starts = [log.append_keyframe(make_keyframe(i, height=16, width=16)) for i in range(12)]
        assert log.position() > starts[-1]
        records = list(log.replay())
        middle = list(log.replay(after=starts[4], before=starts[9]))
    assert len(segment_files(tmp_path)) > 3
    assert starts == sorted(starts) and len({s.segment for s in starts}) > 3
    assert [r.value.keyframe_id for r in records] == list(range(12))
    assert [r.value.keyframe_id for r in middle] == [4, 5, 6, 7, 8]
    assert all(a.end <= b.position for a, b in itertools.pairwise(records))


def test_read_returns_the_record_at_a_position(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path, segment_max_bytes=500) as log:
        starts = [log.append_keyframe(make_keyframe(i)) for i in range(4)]
        assert_same_keyframe(log.read(starts[2]).value, make_keyframe(2))
        with pytest.raises(WalError):
            log.read(Position(starts[2].segment, starts[2].offset + 1))


def test_position_orders_later_appends_after_it(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        assert log.position() == Position(1, 0)
        first = log.append_keyframe(make_keyframe(0))
        mark = log.position()
        assert mark > first and log.append_keyframe(make_keyframe(1)) == mark
    with WriteAheadLog(tmp_path) as log:
        mark = log.position()
        assert log.append_keyframe(make_keyframe(2)) >= mark
    assert Position.from_json(mark.to_json()) == mark


def test_compact_deletes_covered_segments_but_never_the_newest(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path, segment_max_bytes=1) as log:
        starts = [log.append_keyframe(make_keyframe(i)) for i in range(5)]
        removed = log.compact(starts[3])
        assert [p.name for p in removed] == [f"wal-00000{i}.log" for i in (1, 2, 3)]
        assert [r.value.keyframe_id for r in log.replay(after=starts[3])] == [3, 4]
        mark = log.position()
        log.compact(mark)
    assert [p.name for p in segment_files(tmp_path)] == ["wal-000005.log"]
    with WriteAheadLog(tmp_path) as log:  # numbering goes on: new records sort after the mark
        assert log.append_keyframe(make_keyframe(5)) > mark


def test_a_second_writer_is_refused(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as first, WriteAheadLog(tmp_path) as second:
        first.append_keyframe(make_keyframe(0))
        with pytest.raises(WalError, match="another process"):
            second.append_keyframe(make_keyframe(1))
        assert len(list(second.replay())) == 1  # reading needs no lock


def test_records_of_an_unknown_kind_are_skipped_with_a_warning(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(0))
    payload = b"from a newer version"
    prefix = RECORD_HEADER.pack(RECORD_MAGIC, 1, 99, 0, len(payload), 0)[:12]
    crc = zlib.crc32(payload, zlib.crc32(prefix))
    with open(segment_files(tmp_path)[0], "ab") as file:
        file.write(prefix + struct.pack("<I", crc) + payload)
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(1))
        assert [r.value.keyframe_id for r in log.replay()] == [0, 1]
        assert log.last_replay is not None and "unknown kind" in log.last_replay.warnings[0]


def test_a_record_that_passes_its_checksum_but_does_not_decode_is_skipped(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(0))
    payload = struct.pack("<I", 2) + b"{}"  # framed correctly, but no fields
    prefix = RECORD_HEADER.pack(RECORD_MAGIC, 1, wal_module.KIND_GRAPH, 0, len(payload), 0)[:12]
    crc = zlib.crc32(payload, zlib.crc32(prefix))
    with open(segment_files(tmp_path)[0], "ab") as file:
        file.write(prefix + struct.pack("<I", crc) + payload)
    with WriteAheadLog(tmp_path) as log:
        records = list(log.replay())
        assert [r.kind for r in records] == ["keyframe"]
        assert log.last_replay is not None and "undecodable" in log.last_replay.warnings[0]
        with pytest.raises(WalError, match="does not decode"):
            log.read(records[0].end)


def test_segment_header_is_versioned(tmp_path: Path) -> None:
    with WriteAheadLog(tmp_path) as log:
        log.append_keyframe(make_keyframe(0))
    head = segment_files(tmp_path)[0].read_bytes()[: SEGMENT_HEADER.size]
    assert SEGMENT_HEADER.unpack(head) == (wal_module.SEGMENT_MAGIC, wal_module.FORMAT_VERSION, 0)
