"""Round-trip latencies of a running service, measured through ``ngm_client`` (for ngm-bench).

``measure_query_latency`` first sends ``keyframes`` procedural 640x480 keyframes back to back
(a camera sliding along a textured wall 2 m away), timing every acknowledgement and checking that
the service stored them all; then, while the service trains on them, it times SDF queries of
1, 1 000 and 100 000 points inside the observed volume.

Example:
    >>> report = measure_query_latency("tcp/127.0.0.1:7447")   # doctest: +SKIP
    >>> report["sdf"]["1000"]["p50_ms"]                          # doctest: +SKIP
    3.1
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ngm_client import NgmClient, NgmTimeout, warming_note
from ngm_service.transport.service_process import START_TIMEOUT_S

_W, _H, _F = 640, 480, 525.0
_WALL_Z_M = 2.0
_STEP_M = 0.02


def _keyframe(i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = np.eye(4)
    T[0, 3] = i * _STEP_M
    u = np.arange(_W, dtype=np.float32)[None, :] + i * _STEP_M * _F / _WALL_Z_M
    stripes = ((np.sin(u / 9.0) > 0) * 120 + 60).astype(np.uint8)
    rgb = np.repeat(np.broadcast_to(stripes, (_H, _W))[..., None], 3, axis=2).copy()
    depth = np.full((_H, _W), _WALL_Z_M, np.float32)
    depth += rng.normal(0.0, 0.002, depth.shape).astype(np.float32)
    return rgb, depth, T


def _intrinsics() -> dict[str, float]:
    return {"fx": _F, "fy": _F, "cx": (_W - 1) / 2, "cy": (_H - 1) / 2, "width": _W, "height": _H}


def _percentiles(ms: Sequence[float]) -> dict[str, Any]:
    a = np.asarray(ms, dtype=np.float64)
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "n": int(a.size),
        "histogram": _histogram(a),
    }


def _histogram(ms: np.ndarray, bins: int = 16) -> dict[str, list]:
    """Counts over log-spaced edges from the fastest to the slowest sample (report plots)."""
    lo, hi = max(float(ms.min()), 1e-3), max(float(ms.max()), 1e-3)
    edges = np.geomspace(lo, hi * (1 + 1e-9), bins + 1) if hi > lo else np.array([lo, lo + 1e-3])
    counts, _ = np.histogram(np.clip(ms, edges[0], edges[-1]), bins=edges)
    return {"edges": [round(float(e), 4) for e in edges], "counts": counts.tolist()}


def _send(
    ngm: NgmClient, ids: range, rng: np.random.Generator, rate_hz: float | None
) -> tuple[list[float], int]:
    acks, acked = [], 0
    t_start = time.perf_counter()
    for n, kid in enumerate(ids):
        if rate_hz:
            time.sleep(max(0.0, t_start + n / rate_hz - time.perf_counter()))
        rgb, depth, T = _keyframe(kid - ids.start, rng)
        t0 = time.perf_counter()
        ack = ngm.add_keyframe(kid, rgb, depth, _intrinsics(), T, timestamp_s=n / 30)
        acks.append((time.perf_counter() - t0) * 1e3)
        acked += int(ack.id == kid)
    return acks, acked


def measure_ingest(
    ngm: NgmClient,
    keyframes: int,
    first_id: int,
    *,
    paced: int = 30,
    rate_hz: float = 2.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Time keyframe acknowledgements: ``paced`` keyframes at ``rate_hz`` (a SLAM keyframe
    rate), then ``keyframes`` back to back (throughput under back-pressure; all must be acked
    and stored)."""
    rng = np.random.default_rng(seed)
    before = ngm.status().keyframes
    paced_ms, paced_acked = _send(ngm, range(first_id, first_id + paced), rng, rate_hz)
    start = first_id + paced
    t0 = time.perf_counter()
    burst_ms, acked = _send(ngm, range(start, start + keyframes), rng, None)
    burst_s = time.perf_counter() - t0
    stored, drained_s = _wait_stored(ngm, before + paced + keyframes)
    return {
        "paced": {**_percentiles(paced_ms), "rate_hz": rate_hz, "acked": paced_acked},
        "back_to_back": {
            **_percentiles(burst_ms),
            "sent": keyframes,
            "acked": acked,
            "stored": stored - before - paced,
            "send_s": burst_s,
            "drained_s": drained_s,
        },
    }


def _wait_stored(ngm: NgmClient, target: int, timeout_s: float = 300.0) -> tuple[int, float]:
    """Acks come once a keyframe is accepted; wait until the map holds them all (bounded)."""
    t0 = time.perf_counter()
    while True:
        count = ngm.status().keyframes
        if count >= target or time.perf_counter() - t0 > timeout_s:
            return count, time.perf_counter() - t0
        time.sleep(0.2)


def _wait_training(ngm: NgmClient, steps: int = 20, timeout_s: float = 600.0) -> Any:
    """Wait until the service has run a few training steps (the first may compile for tens of
    seconds, during which queries wait); returns the status then."""
    deadline = time.perf_counter() + timeout_s
    first = None
    while True:
        try:
            status = ngm.status()
        except NgmTimeout:
            status = None
        if status is not None:
            first = status.iterations if first is None else first
            if status.iterations >= first + steps or time.perf_counter() > deadline:
                return status
        time.sleep(0.5)


def _points(n: int, rng: np.random.Generator, keyframes: int) -> np.ndarray:
    x = rng.uniform(-1.0, 1.0 + keyframes * _STEP_M, n)
    y = rng.uniform(-0.8, 0.8, n)
    z = rng.uniform(_WALL_Z_M - 0.3, _WALL_Z_M + 0.1, n)
    return np.stack([x, y, z], axis=1).astype(np.float32)


def measure_sdf(
    ngm: NgmClient, sizes: Sequence[int], repeats: dict[int, int], keyframes: int, seed: int = 0
) -> dict[str, Any]:
    """Time SDF round trips for each point count."""
    rng = np.random.default_rng(seed + 1)
    out: dict[str, Any] = {}
    for n in sizes:
        pts = _points(n, rng, keyframes)
        ms, observed, timeouts = [], 0.0, 0
        for _ in range(repeats.get(n, 50) + 1):  # the first is a warm-up
            t0 = time.perf_counter()
            try:
                res = ngm.sdf(pts)
            except NgmTimeout:
                timeouts += 1
                continue
            ms.append((time.perf_counter() - t0) * 1e3)
            observed = float(res.observed.mean())
        out[str(n)] = {
            **_percentiles(ms[1:] or ms),
            "observed_fraction": observed,
            "timeouts": timeouts,
        }
    return out


def measure_query_latency(
    endpoint: str,
    map_id: str = "default",
    *,
    sizes: Sequence[int] = (1, 1_000, 100_000),
    repeats: dict[int, int] | None = None,
    keyframes: int = 300,
    first_keyframe_id: int = 1_000_000,
    ready_timeout_s: float = 60.0,
) -> dict[str, Any]:
    """Measure ingest and query latencies of a running service.

    Args:
        endpoint: Zenoh router endpoint, e.g. ``tcp/127.0.0.1:7447``.
        map_id: Map to measure.
        sizes: SDF point counts to time.
        repeats: Queries per size (default 200 for ≤ 1 000 points, 30 above).
        keyframes: Keyframes sent back to back (0: skip the ingest part).
        first_keyframe_id: Id of the first keyframe sent (chosen not to clash).
        ready_timeout_s: Longest wait for the service.

    Returns:
        ``{"ingest": {...p50_ms, p99_ms, sent, acked, stored}, "sdf": {"1": {...}, ...},
        "training": {"iterations_before", "iterations_after", "iterations_per_s"}, "device"}``.
    """
    reps = repeats or {n: (200 if n <= 1_000 else 30) for n in sizes}
    with NgmClient.connect(
        endpoint, map_id, connect_timeout_s=ready_timeout_s, timeout_s=60.0
    ) as ngm:
        status = ngm.wait_until_ready(ready_timeout_s)
        if status.warming:  # time the service at full speed; go on if it is not by then
            print(f"ngm-bench query: {warming_note(status)}; waiting for it", file=sys.stderr)
            status = ngm.wait_until_warm(START_TIMEOUT_S)
        ingest = measure_ingest(ngm, keyframes, first_keyframe_id) if keyframes else {}
        before = _wait_training(ngm)
        sdf = measure_sdf(ngm, sizes, reps, keyframes)
        after = ngm.status()
    return {
        "endpoint": endpoint,
        "device": status.device,
        "mode": status.mode,
        "ingest_640x480": ingest,
        "sdf": sdf,
        "training": {
            "iterations_before": before.iterations,
            "iterations_after": after.iterations,
            "iterations_per_s": after.iterations_per_s,
        },
    }
