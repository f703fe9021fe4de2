"""The soak's load: SDF query clients at full rate and one ingest client at a fixed rate.

Both run as threads until ``stop_at`` (``time.monotonic``) and count into one :class:`Tally`.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ngm_client import NgmBusy, NgmClient, NgmError
from ngm_service.transport.soak_scene import Corridor, answer_is_wrong, query_points


@dataclass
class Tally:
    """Counters shared by the soak threads."""

    latencies_ms: list[float] = field(default_factory=list)
    window_ms: list[float] = field(default_factory=list)
    window_busy: int = 0
    busy: int = 0
    wrong: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    ingest_acked: int = 0
    acked_before: int = 0
    """Keyframes acknowledged before the loaded phase (counted by ``take_window`` only)."""
    ingest_busy: int = 0
    ingest_skipped: int = 0
    ingest_errors: Counter[str] = field(default_factory=Counter)
    camera_x: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def take_window(self) -> tuple[list[float], int, int]:
        """Latencies and BUSY answers since the last call (cleared), keyframes acknowledged."""
        with self.lock:
            out = self.window_ms, self.window_busy, self.acked_before + self.ingest_acked
            self.window_ms, self.window_busy = [], 0
        return out


def query_loop(
    ngm: NgmClient, follow: bool, points: int, seed: int, stop_at: float, tally: Tally
) -> None:
    """SDF queries back to back: at the start of the wall (fixed points) or, with ``follow``,
    around the camera's last acknowledged position (fresh points each time)."""
    rng = np.random.default_rng(seed)
    pts = query_points(rng, points, -0.5, 1.5)
    while time.monotonic() < stop_at:
        if follow:
            x = tally.camera_x
            pts = query_points(rng, points, x - 1.0, x + 0.5)
        t0 = time.perf_counter()
        try:
            res = ngm.sdf(pts)
        except NgmBusy:
            with tally.lock:
                tally.busy += 1
                tally.window_busy += 1
            continue
        except NgmError as exc:
            with tally.lock:
                tally.errors[type(exc).__name__] += 1
            continue
        ms = (time.perf_counter() - t0) * 1e3
        wrong = answer_is_wrong(res.observed, res.sdf_m, pts)
        with tally.lock:
            tally.latencies_ms.append(ms)
            tally.window_ms.append(ms)
            tally.wrong += wrong


def ingest_loop(
    ngm: NgmClient, path: Corridor, first_id: int, hz: float, stop_at: float, tally: Tally
) -> None:
    """Keyframe ``tick + 2`` at each tick of ``hz`` until ``stop_at``, like a camera in real
    time: when an acknowledgement comes late the ticks missed meanwhile are skipped (counted
    in ``ingest_skipped``), so the camera's path, and when it stops reaching new wall, do not
    depend on how fast the service acknowledges."""
    t_start, last = time.monotonic(), -1
    while (now := time.monotonic()) < stop_at:
        tick = int((now - t_start) * hz)
        if tick <= last:
            time.sleep(min(t_start + (last + 1) / hz, stop_at) - now)
            continue
        k = tick + 2  # keyframes 0 and 1 were sent before the loaded phase
        with tally.lock:
            tally.ingest_skipped += tick - last - 1
        last = tick
        rgb, depth, T, K = path.keyframe(k)
        try:
            ngm.add_keyframe(first_id + k, rgb, depth, K, T, timestamp_s=float(k) / hz)
            with tally.lock:
                tally.ingest_acked += 1
                tally.camera_x = float(T[0, 3])
        except NgmBusy:
            with tally.lock:
                tally.ingest_busy += 1
        except NgmError as exc:
            with tally.lock:
                tally.ingest_errors[type(exc).__name__] += 1
