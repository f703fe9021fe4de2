"""What the stall and fairness tests measure: a planner's small SDF queries and the training rate.

``Probe`` is another client asking for 1,000 points at 10 Hz and recording each latency with
the time it was sent; ``rate_windows`` samples the training rate (steps per second) over
consecutive windows. Both are compared between phases of one test (medians), so a noisy
2-core CPU shifts both sides alike.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ngm_client import NgmClient, NgmError


def build_map(client: NgmClient, frames: list[Any], svc: Any, timeout_s: float = 60.0) -> None:
    """Send the frames as keyframes and wait until the service trains on all of them."""
    for i, f in enumerate(frames):
        client.add_keyframe(i, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    deadline = time.monotonic() + timeout_s
    while client.status().keyframes < len(frames) or svc.engine.iterations < 10:
        assert time.monotonic() < deadline, "the map was not built in time"
        time.sleep(0.1)


class Probe:
    """A planner: 1,000-point SDF queries (no gradient) at ``period_s``, on its own thread.

    Args:
        client: Its own client (session).
        center_W: The points are drawn within 1 m of it.
        period_s: Pause between two queries.
    """

    def __init__(self, client: NgmClient, center_W: np.ndarray, period_s: float = 0.1) -> None:
        rng = np.random.default_rng(1)
        self.points = (center_W + rng.uniform(-1.0, 1.0, (1000, 3))).astype(np.float32)
        self.client = client
        self.period_s = period_s
        self.samples: list[tuple[float, float]] = []  # (sent at, latency s)
        self.failures: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="probe", daemon=True)

    def __enter__(self) -> Probe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(15.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.client.sdf(self.points, timeout_s=5.0)
                self.samples.append((t0, time.monotonic() - t0))
            except NgmError as exc:
                self.failures.append((t0, repr(exc)))
            self._stop.wait(self.period_s)

    def latencies(self, start_s: float, stop_s: float) -> list[float]:
        """Latencies of the queries sent in ``[start_s, stop_s)`` (``time.monotonic``)."""
        return [lat for t, lat in list(self.samples) if start_s <= t < stop_s]


def rate_windows(iterations: Callable[[], int], n: int, window_s: float) -> list[float]:
    """Training steps per second over ``n`` consecutive windows of ``window_s``."""
    rates = []
    for _ in range(n):
        i0, t0 = iterations(), time.monotonic()
        time.sleep(window_s)
        rates.append((iterations() - i0) / (time.monotonic() - t0))
    return rates


def p50_ms(latencies: list[float]) -> float:
    """Median latency in milliseconds (inf when there is none)."""
    return statistics.median(latencies) * 1e3 if latencies else float("inf")


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``cond`` every 20 ms until true; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)
