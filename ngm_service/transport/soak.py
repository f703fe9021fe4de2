"""Soak test of a service: concurrent SDF clients at full rate plus steady ingest, sampled.

``run_soak`` opens ``clients`` query sessions that send 1,000-point SDF queries back to back and
one ingest session that sends keyframes at ``ingest_hz`` for ``seconds`` (a tick that passes
while an acknowledgement is awaited is skipped, as a camera in real time would). The keyframes
follow a camera along a long wall (``soak_scene``): for the first ``growth_fraction`` of the run
it travels to new wall and the service keeps adding fields, then it goes back and forth over
what it saw, so the map stops growing while keyframes keep arriving. Half of the query clients
ask the start of the wall, half the stretch the camera is at. Every few seconds a sampler
records the service's RSS, fields, keyframes, the window's SDF latency, and (with a data dir on
this machine) checkpoints, log bytes and spilled keyframes on disk (``soak_monitor``).

It reports SDF latency percentiles, BUSY counts, every other error by type, answers that
contradict the wall (``wrong_answers``: a point far from it reported observed, or the sign of
the SDF off at observed points 3-9 cm from it), training progress, the timeline and its
summary (``rss_max_over_start_after_growth``, checkpoints written and kept, log MiB). Loopback
only by intent; it talks to the service through ``ngm_client`` alone.

Without ``--connect`` it starts ``ngm-service serve`` itself (cpu profile, continuous mode, a
fresh data dir, an embedded router on a free loopback port) with the caps on: keyframe RAM cap
with spill, periodic checkpoints (``--checkpoint-interval-s``, default ``seconds / 30``, at
least 10 s), 3 kept, log compaction, 8 MiB log segments. ``ngm-bench soak`` runs the same and
appends the report to ``benchmarks/results/<date>-soak.json``.

Example:
    python -m ngm_service.transport.soak --seconds 1800 --json
    python -m ngm_service.transport.soak --seconds 60 --connect tcp/127.0.0.1:7447 --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.transport.soak_scene import Corridor, answer_is_wrong

__all__ = ["add_arguments", "answer_is_wrong", "run_from_args", "run_soak", "soak_settings"]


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
    growth_fraction: float = 0.4,
    corridor_m: float = 30.0,
    sample_s: float | None = None,
    service_pid: int | None = None,
    data_dir: Path | None = None,
    client_kwargs: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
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
        growth_fraction: Share of the keyframes that travel to new wall.
        corridor_m: Wall travelled while growing (at most 5 cm per keyframe).
        sample_s: Seconds between samples (default ``seconds / 20``, within 1-5 s).
        service_pid: Pid of the service when it runs here (RSS from ``/proc``).
        data_dir: The service's data dir when readable here (checkpoints, log, spill).
        client_kwargs: Extra ``NgmClient.connect`` options (e.g. credentials).
        progress: Called with a progress line about once a minute, or None.

    Returns:
        The report (JSON-serialisable).
    """
    from ngm_client import NgmClient  # zenoh: imported when run (ngm-bench builds its parser)
    from ngm_service.transport.soak_load import Tally, ingest_loop, query_loop
    from ngm_service.transport.soak_monitor import Sampler

    path = Corridor.for_run(round(seconds * ingest_hz) + 2, growth_fraction, corridor_m, size)
    every_s = sample_s or min(5.0, max(1.0, seconds / 20.0))
    kw = {"connect_timeout_s": 30.0, "timeout_s": 30.0, **(client_kwargs or {})}
    sessions = [NgmClient.connect(endpoint, map_id, **kw) for _ in range(clients + 1)]
    try:
        ingest, queriers = sessions[0], sessions[1:]
        ingest.wait_until_ready(60.0)
        for k in range(2):  # something to query from the start
            rgb, depth, T, K = path.keyframe(k)
            ingest.add_keyframe(first_id + k, rgb, depth, K, T)
        st0 = ingest.status()
        tally, t0 = Tally(acked_before=2), time.monotonic()
        sampler = Sampler(
            ingest.status, tally.take_window, every_s, service_pid, data_dir, progress
        )
        sampler.start()
        stop_at = t0 + seconds
        threads = [
            threading.Thread(
                target=query_loop,
                args=(q, i % 2 == 1, points, seed + i, stop_at, tally),
                daemon=True,
            )
            for i, q in enumerate(queriers)
        ]
        threads.append(
            threading.Thread(
                target=ingest_loop,
                args=(ingest, path, first_id, ingest_hz, stop_at, tally),
                daemon=True,
            )
        )
        for t in threads:
            t.start()
        for t in threads:
            t.join(seconds + 120.0)
        elapsed = time.monotonic() - t0
        sampler.finish()
        st1 = ingest.status()
    finally:
        for s in sessions:
            s.close()
    lat = np.asarray(tally.latencies_ms or [float("nan")])
    return {
        "target_s": seconds,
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
        "errors": dict(tally.errors + sampler.errors),
        "ingest_hz": ingest_hz,
        "ingest_acked": tally.ingest_acked,
        "ingest_busy": tally.ingest_busy,
        "ingest_skipped": tally.ingest_skipped,
        "ingest_acked_per_s": round(tally.ingest_acked / elapsed, 2),
        "ingest_errors": dict(tally.ingest_errors),
        "keyframes": [st0.keyframes, st1.keyframes],
        "fields": [st0.fields, st1.fields],
        "iterations": [st0.iterations, st1.iterations],
        "iterations_per_s": round((st1.iterations - st0.iterations) / elapsed, 2),
        "status_iterations_per_s": round(st1.iterations_per_s, 2),
        "device": st1.device,
        "profile": st1.profile,
        "corridor_m": round(path.length_m, 3),
        "growth_keyframes": path.growth_keyframes,
        "growth_s": round((path.growth_keyframes - 2) / ingest_hz, 1),
        "sample_s": every_s,
        **sampler.summary(),
        "timeline": sampler.timeline(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }


def soak_settings(
    seconds: float,
    keyframe_ram_mb: float = 32.0,
    checkpoint_interval_s: float | None = None,
    wal_segment_mb: int = 8,
) -> dict[str, Any]:
    """Settings overrides of the service the soak starts: the caps on (module docstring)."""
    interval = checkpoint_interval_s or max(10.0, seconds / 30.0)
    storage = {"keyframe_ram_mb": keyframe_ram_mb, "checkpoint_interval_s": interval}
    storage |= {"checkpoints_kept": 3, "wal_compaction": True}
    storage["wal_segment_max_bytes"] = int(wal_segment_mb) << 20
    return {"engine": {"mode": "continuous"}, "storage": storage}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The soak's options (shared with ``ngm-bench soak``)."""
    p.add_argument("--connect", default=None, help="router of a running service (else start one)")
    p.add_argument("--map-id", default="default")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--ingest-hz", type=float, default=5.0)
    p.add_argument("--size", type=int, nargs=2, default=(160, 120), metavar=("W", "H"))
    p.add_argument("--first-id", type=int, default=1_000_000)
    p.add_argument("--growth-fraction", type=float, default=0.4, help="share of new wall")
    p.add_argument("--corridor-m", type=float, default=30.0, help="wall travelled, metres")
    p.add_argument("--sample-s", type=float, default=None, help="seconds between samples")
    g = p.add_argument_group("the service the soak starts (without --connect)")
    g.add_argument("--profile", default="cpu")
    g.add_argument("--keyframe-ram-mb", type=float, default=32.0)
    g.add_argument("--checkpoint-interval-s", type=float, default=None)
    g.add_argument("--wal-segment-mb", type=int, default=8)
    p.add_argument("--json", action="store_true", help="print JSON only")


def run_from_args(
    args: argparse.Namespace, log: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the soak the options describe: against ``--connect``, or a service started here
    (``log``: progress lines, or None)."""
    from ngm_service.transport.service_process import ServiceProcess

    opts = {"clients": args.clients, "points": args.points, "ingest_hz": args.ingest_hz}
    opts |= {"size": tuple(args.size), "map_id": args.map_id, "first_id": args.first_id}
    opts |= {"growth_fraction": args.growth_fraction, "corridor_m": args.corridor_m}
    opts |= {"sample_s": args.sample_s, "progress": log}
    if args.connect:
        return run_soak(args.connect, args.seconds, **opts)
    settings = soak_settings(
        args.seconds, args.keyframe_ram_mb, args.checkpoint_interval_s, args.wal_segment_mb
    )
    if args.map_id != "default":
        settings["transport"] = {"map_id": args.map_id}
    svc = ServiceProcess(args.profile, settings, log, prefix="ngm-soak-", data_dir=True)
    with svc:
        client, _ready = svc.connect()
        client.close()
        assert svc.proc is not None
        here = {"service_pid": svc.proc.pid, "data_dir": svc.data_dir}
        report = run_soak(svc.endpoint, args.seconds, **here, **opts)
    return {**report, "service_settings": settings, "service_exit_code": svc.exit_code}


def bad(report: dict[str, Any]) -> bool:
    """Whether the report shows an error or a wrong answer."""
    return bool(report["errors"] or report["ingest_errors"] or report["wrong_answers"])


def main(argv: list[str] | None = None) -> int:
    """Command line: run the soak and print the report."""
    p = argparse.ArgumentParser(prog="python -m ngm_service.transport.soak", description=__doc__)
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    add_arguments(p)
    args = p.parse_args(argv)
    report = run_from_args(args, None if args.json else lambda m: print(m, file=sys.stderr))
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            if k != "timeline":
                print(f"{k:>32}: {v}")
    return 1 if bad(report) else 0


if __name__ == "__main__":
    sys.exit(main())
