"""Soak test of a running service: concurrent SDF clients at full rate plus steady ingest.

``run_soak`` opens ``clients`` query sessions that send 1,000-point SDF queries back to back and
one ingest session that sends procedural keyframes at ``ingest_hz``, for ``seconds``. It reports
SDF latency percentiles, BUSY counts, every other error by type, answers that contradict the
scene (``wrong_answers``: a point far from the wall reported observed, or the sign of the SDF
off at observed points 3-9 cm from the wall, against the known wall), and training progress
from ``status``. Loopback only by intent (issue 4 item 4); it talks through ``ngm_client`` alone.

Example:
    python -m ngm_service.transport.soak --seconds 60 --connect tcp/127.0.0.1:7447 --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ngm_client import NgmBusy, NgmClient, NgmError

_WALL_Z_M = 2.0
_FAR_POINTS = 8
"""Query points 60 m away from everything (must be unobserved), after the wall's points."""


@dataclass
class _Tally:
    """Counters shared by the soak threads."""

    latencies_ms: list[float] = field(default_factory=list)
    busy: int = 0
    wrong: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    ingest_acked: int = 0
    ingest_busy: int = 0
    ingest_errors: Counter[str] = field(default_factory=Counter)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _keyframe(i: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A camera sliding along a textured wall ``_WALL_Z_M`` away (deterministic in ``i``)."""
    f = 0.8 * width
    T = np.eye(4)
    T[0, 3] = 0.02 * (i % 50)
    u = np.arange(width, dtype=np.float32)[None, :] + T[0, 3] * f / _WALL_Z_M
    stripes = ((np.sin(u / 9.0) > 0) * 120 + 60).astype(np.uint8)
    rgb = np.repeat(np.broadcast_to(stripes, (height, width))[..., None], 3, axis=2).copy()
    noise = np.random.default_rng(i).normal(0.0, 0.002, (height, width)).astype(np.float32)
    depth = np.full((height, width), _WALL_Z_M, np.float32) + noise
    K = {"fx": f, "fy": f, "cx": (width - 1) / 2, "cy": (height - 1) / 2}
    return rgb, depth, T, {**K, "width": width, "height": height}


def answer_is_wrong(observed: np.ndarray, sdf_m: np.ndarray, pts: np.ndarray) -> bool:
    """Whether an SDF answer at the soak's points contradicts the wall: a far point observed,
    or fewer than 90 % of the observed points 3-9 cm from the wall on its side of it."""
    far = slice(len(pts) - _FAR_POINTS, None)
    if observed[far].any():
        return True
    truth = _WALL_Z_M - pts[:-_FAR_POINTS, 2]
    near = observed[:-_FAR_POINTS] & (np.abs(truth) > 0.03) & (np.abs(truth) < 0.09)
    if near.sum() < 50:  # too little of the wall mapped yet to judge
        return False
    agree = np.sign(sdf_m[:-_FAR_POINTS][near]) == np.sign(truth[near])
    return bool(agree.mean() < 0.9)


def _query_loop(ngm: NgmClient, pts: np.ndarray, stop_at: float, tally: _Tally) -> None:
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        try:
            res = ngm.sdf(pts)
        except NgmBusy:
            with tally.lock:
                tally.busy += 1
            continue
        except NgmError as exc:
            with tally.lock:
                tally.errors[type(exc).__name__] += 1
            continue
        ms = (time.perf_counter() - t0) * 1e3
        wrong = answer_is_wrong(res.observed, res.sdf_m, pts)
        with tally.lock:
            tally.latencies_ms.append(ms)
            tally.wrong += wrong


def _ingest_loop(
    ngm: NgmClient, first_id: int, hz: float, size: tuple[int, int], stop_at: float, tally: _Tally
) -> None:
    n, t_start = 0, time.monotonic()
    while True:
        due = t_start + n / hz
        if due >= stop_at:
            return
        time.sleep(max(0.0, due - time.monotonic()))
        rgb, depth, T, K = _keyframe(first_id + n, *size)
        try:
            ngm.add_keyframe(first_id + n, rgb, depth, K, T, timestamp_s=float(n) / hz)
            with tally.lock:
                tally.ingest_acked += 1
        except NgmBusy:
            with tally.lock:
                tally.ingest_busy += 1
        except NgmError as exc:
            with tally.lock:
                tally.ingest_errors[type(exc).__name__] += 1
        n += 1


def run_soak(
    endpoint: str,
    seconds: float = 60.0,
    *,
    clients: int = 8,
    points: int = 1000,
    ingest_hz: float = 5.0,
    size: tuple[int, int] = (160, 120),
    map_id: str = "default",
    first_id: int = 1_000_000,
    seed: int = 0,
    client_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the soak against a service and report.

    Args:
        endpoint: Router endpoint of the service (loopback).
        seconds: Length of the loaded phase.
        clients: Concurrent SDF query clients (one Zenoh session each).
        points: Points per SDF query.
        ingest_hz: Keyframes per second sent by the ingest client.
        size: Keyframe (width, height).
        map_id: Map to talk to.
        first_id: First keyframe id used (ids after it must be unused in the map).
        seed: Seed of the query points.
        client_kwargs: Extra ``NgmClient.connect`` options (e.g. credentials).

    Returns:
        The report (JSON-serialisable).
    """
    kw = {"connect_timeout_s": 30.0, "timeout_s": 30.0, **(client_kwargs or {})}
    sessions = [NgmClient.connect(endpoint, map_id, **kw) for _ in range(clients + 1)]
    try:
        ingest, queriers = sessions[0], sessions[1:]
        ingest.wait_until_ready(60.0)
        for i in range(2):  # something to query from the start
            rgb, depth, T, K = _keyframe(first_id + 10_000 + i, *size)
            ingest.add_keyframe(first_id + 10_000 + i, rgb, depth, K, T)
        rng = np.random.default_rng(seed)
        pts = np.stack(
            [rng.uniform(-0.5, 1.5, points), rng.uniform(-0.5, 0.5, points),
             rng.uniform(1.8, 2.2, points)], axis=1,
        )  # fmt: skip
        far = np.column_stack([np.full(_FAR_POINTS, 60.0), rng.uniform(-1, 1, (_FAR_POINTS, 2))])
        pts = np.concatenate([pts, far]).astype(np.float32)
        st0 = ingest.status()
        tally, t0 = _Tally(), time.monotonic()
        stop_at = t0 + seconds
        threads = [
            threading.Thread(target=_query_loop, args=(q, pts, stop_at, tally), daemon=True)
            for q in queriers
        ]
        threads.append(
            threading.Thread(
                target=_ingest_loop,
                args=(ingest, first_id, ingest_hz, size, stop_at, tally),
                daemon=True,
            )
        )
        for t in threads:
            t.start()
        for t in threads:
            t.join(seconds + 120.0)
        elapsed = time.monotonic() - t0
        st1 = ingest.status()
    finally:
        for s in sessions:
            s.close()
    lat = np.asarray(tally.latencies_ms or [float("nan")])
    return {
        "seconds": round(elapsed, 2),
        "clients": clients,
        "points": points,
        "queries": len(tally.latencies_ms),
        "queries_per_s": round(len(tally.latencies_ms) / elapsed, 1),
        "sdf_p50_ms": round(float(np.percentile(lat, 50)), 2),
        "sdf_p99_ms": round(float(np.percentile(lat, 99)), 2),
        "sdf_max_ms": round(float(lat.max()), 2),
        "busy": tally.busy,
        "busy_fraction": round(tally.busy / max(1, tally.busy + len(tally.latencies_ms)), 4),
        "wrong_answers": tally.wrong,
        "errors": dict(tally.errors),
        "ingest_hz": ingest_hz,
        "ingest_acked": tally.ingest_acked,
        "ingest_busy": tally.ingest_busy,
        "ingest_errors": dict(tally.ingest_errors),
        "keyframes": [st0.keyframes, st1.keyframes],
        "iterations": [st0.iterations, st1.iterations],
        "iterations_per_s": round((st1.iterations - st0.iterations) / elapsed, 2),
        "status_iterations_per_s": round(st1.iterations_per_s, 2),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    """Command line: run the soak and print the report."""
    p = argparse.ArgumentParser(prog="python -m ngm_service.transport.soak", description=__doc__)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="router endpoint")
    p.add_argument("--map-id", default="default")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--ingest-hz", type=float, default=5.0)
    p.add_argument("--size", type=int, nargs=2, default=(160, 120), metavar=("W", "H"))
    p.add_argument("--first-id", type=int, default=1_000_000)
    p.add_argument("--json", action="store_true", help="print JSON only")
    args = p.parse_args(argv)
    report = run_soak(
        args.connect,
        args.seconds,
        clients=args.clients,
        points=args.points,
        ingest_hz=args.ingest_hz,
        size=tuple(args.size),
        map_id=args.map_id,
        first_id=args.first_id,
    )
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k:>24}: {v}")
    bad = report["errors"] or report["ingest_errors"] or report["wrong_answers"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
