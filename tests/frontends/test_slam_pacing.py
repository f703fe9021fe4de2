"""What ``ngm-slam`` does beside tracking: a rated run gets its frames as a camera delivers
them (loaded before the clock starts, not as the tracker asks), keyframes and graph updates
leave in order from a sender thread and its failures reach the tracker, colour is reduced by
exact block means, and the OpenMP variable is set for the front-end only."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ngm_frontends.slam import SlamStats, paced
from ngm_frontends.slam_sender import OrderedSender
from ngm_frontends.slam_tracking import reduce, set_process_openmp_threads


class _SlowRecording:
    """A recording whose frames take ``load_s`` each to read (decoding, rendering)."""

    def __init__(self, n: int, load_s: float) -> None:
        self.n, self.load_s, self.loaded = n, load_s, 0

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        time.sleep(self.load_s)
        self.loaded += 1
        return type("Frame", (), {"index": i, "rgb": np.zeros((4, 4, 3), np.uint8),
                                  "depth_m": np.zeros((4, 4), np.float32)})()  # fmt: skip


def test_a_rated_run_gets_frames_loaded_before_the_clock_starts() -> None:
    rec, stats = _SlowRecording(12, 0.06), SlamStats()
    # 50 Hz: a frame is due every 20 ms, each takes 60 ms to load; loaded on demand, two of
    # every three would be skipped
    frames = paced(rec, 50.0, stats)
    first = next(frames)
    assert first.index == 0 and rec.loaded == 12  # all in memory before the first is given
    got = [0] + [f.index for f in frames]
    assert got[-1] == 11 and stats.skipped <= 2 and len(got) + stats.skipped == 12


def test_a_recording_beyond_the_buffer_is_read_ahead_in_order() -> None:
    rec, stats = _SlowRecording(10, 0.0), SlamStats()
    per = 4 * 4 * 3 + 4 * 4 * 4
    got = [f.index for f in paced(rec, 1000.0, stats, buffer_bytes=3 * per)]
    assert got == sorted(got) and got[-1] == 9 and len(got) + stats.skipped == 10


def test_without_a_rate_frames_are_loaded_as_asked_for() -> None:
    rec, stats = _SlowRecording(3, 0.0), SlamStats()
    it = paced(rec, None, stats)
    next(it)
    assert rec.loaded == 1


def test_the_sender_keeps_order_and_does_not_block_the_caller() -> None:
    sender, done, gate = OrderedSender(max_pending=8), [], threading.Event()
    sender.submit(gate.wait)
    t0 = time.perf_counter()
    for i in range(5):
        sender.submit(done.append, i)
    assert time.perf_counter() - t0 < 0.5 and done == []  # queued behind the slow first call
    gate.set()
    sender.close(timeout_s=5)
    assert done == [0, 1, 2, 3, 4] and sender.sent == 6


def test_a_failed_send_reaches_the_tracker_and_stops_later_sends() -> None:
    sender, done = OrderedSender(), []

    def fail() -> None:
        raise ConnectionError("service gone")

    sender.submit(fail)
    sender.submit(done.append, 1)
    with pytest.raises(ConnectionError, match="service gone"):
        sender.close(timeout_s=5)
    assert done == []  # a keyframe after a lost one is not sent as if all had landed
    with pytest.raises(ConnectionError):
        sender.submit(done.append, 2)


def test_colour_is_reduced_by_exact_block_means() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (479, 637, 3), dtype=np.uint8)
    depth = rng.random((479, 637)).astype(np.float32)
    color, d, _ = reduce(rgb, depth, np.eye(3), 200)  # factor 4, ragged edges dropped
    ref = rgb[:476, :636].reshape(119, 4, 159, 4, 3).astype(np.float64).mean(axis=(1, 3)) / 255
    assert color.shape == (119, 159, 3) and d.shape == (119, 159)
    np.testing.assert_allclose(color, ref, atol=1e-6)


def test_the_openmp_variable_is_set_only_where_the_user_left_it_unset(monkeypatch) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert set_process_openmp_threads(1) is None
    import os

    assert os.environ["OMP_NUM_THREADS"] == "1"
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert set_process_openmp_threads(1) == "3" and os.environ["OMP_NUM_THREADS"] == "3"
