"""Fairness on the SDF lane: a planner's small query is not starved by other clients' big ones
(security issue, item 3).

A real service (continuous training on six keyframes of the synthetic room) and real clients on
loopback Zenoh. Four clients each flood the service with 4M-point SDF queries with gradients
(each would keep the query thread busy for tens of seconds on a 2-core CPU, longer than the
query deadline) while a fifth client asks for 1,000 points at 10 Hz: its p50 stays <= 50 ms and
none of its queries times out. The big queries are answered in chunks with the waiting small queries
first (``engine.sdf_chunks``), and those whose deadline passes are dropped between two chunks.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmError
from ngm_service.app import start_service
from tests.conftest import tiny_settings
from tests.hardening.load_probe import Probe, build_map, p50_ms, wait_for

FLOOD_POINTS = 4_000_000
FLOODERS = 4
MEASURE_S = 12.0
STAGGER_S = 1.5
"""Between two flooders' first queries: four 48 MB queries sent at the same instant made the
router drop the service's link for ~10 s (no service answered, for anyone), a transport matter
that is not what this test measures."""


@pytest.fixture
def served(frames: list[Any]):
    # the default deployment: the service's own embedded router, each client on its own link
    # (behind a separate router the four 48 MB queries could also congest the service's link)
    transport = {"mode": "router", "listen": ["tcp/127.0.0.1:0"], "connect": []}
    svc = start_service(tiny_settings("tcp/127.0.0.1:1", transport=transport))
    client = NgmClient.connect(svc.endpoint, timeout_s=30.0)
    client.wait_until_ready(60.0)
    build_map(client, frames, svc)
    yield svc, client
    client.close()
    svc.close()


def test_fairness_small_sdf_queries_go_first_under_a_4m_point_flood(served, frames):
    svc, _ = served
    center = frames[0].T_W_C[:3, 3]
    rng = np.random.default_rng(0)
    big = (center + rng.uniform(-1.5, 1.5, (FLOOD_POINTS, 3))).astype(np.float32)
    stop = threading.Event()
    answered, errors = [0] * FLOODERS, [0] * FLOODERS
    kinds: set[str] = set()
    flooders = [NgmClient.connect(svc.endpoint, timeout_s=30.0) for _ in range(FLOODERS)]

    def flood(i: int) -> None:
        while not stop.is_set():
            try:
                flooders[i].sdf(big, with_grad=True, timeout_s=30.0)
                answered[i] += 1
            except NgmError as exc:  # TIMEOUT: dropped at the service's query deadline
                errors[i] += 1
                kinds.add(type(exc).__name__)

    planner = NgmClient.connect(svc.endpoint, timeout_s=10.0)
    threads = [threading.Thread(target=flood, args=(i,), daemon=True) for i in range(FLOODERS)]
    try:
        with Probe(planner, center) as probe:
            time.sleep(3.0)
            t_quiet = time.monotonic()
            quiet = probe.latencies(0.0, t_quiet)
            for t in threads:  # staggered, as clients come; see docs/hardening.md (burst)
                t.start()
                time.sleep(STAGGER_S)
            wait_for(lambda: svc.engine.chunked_queries >= FLOODERS - 1, 30.0, "the flood")
            t0, in_chunks = time.monotonic(), []
            while time.monotonic() < t0 + MEASURE_S:
                time.sleep(0.5)
                in_chunks.append(svc.engine.chunked_queries)
            loaded = probe.latencies(t0, time.monotonic())
            failures = [f for f in probe.failures if f[0] >= t0]
    finally:
        stop.set()
        for t in threads:
            t.join(40.0)
        for c in [planner, *flooders]:
            c.close()
    print(
        f"\nplanner 1k-point SDF p50 {p50_ms(quiet):.1f} ms alone, {p50_ms(loaded):.1f} ms "
        f"under {FLOODERS} clients flooding {FLOOD_POINTS:,}-point gradient queries "
        f"({len(loaded)} answers in {MEASURE_S:.0f} s, {len(failures)} failed; big queries "
        f"in chunks: median {np.median(in_chunks):.0f}; big ones answered {sum(answered)}, "
        f"failed {sum(errors)} {sorted(kinds)})"
    )
    assert np.median(in_chunks) >= FLOODERS - 1  # the flood was there while measured
    # no planner query may time out; "no service answered" is the transport's burst (see
    # STAGGER_S: the flooders' resends may still meet), tolerated a few times
    timeouts = [f for f in failures if "Unavailable" not in f[1]]
    assert len(loaded) >= MEASURE_S * 4 and not timeouts and len(failures) <= 3, failures[:4]
    assert p50_ms(loaded) <= 50.0
