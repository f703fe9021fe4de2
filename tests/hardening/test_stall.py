"""No request stalls the map: mesh and render queries are bounded in cost, share the worker with
training, and are dropped at their deadline (security issue, item 2).

A real service (continuous training on six keyframes of the synthetic room) and real clients on
loopback Zenoh. A render or mesh beyond ``engine.max_render_cost`` / ``engine.max_mesh_cells``
(a 2048x2048 render with normals, a 5 mm mesh of bounds +-1e6) is refused with INVALID_REQUEST
naming the field, the cost and the limit, before anything runs. During the largest render and
the largest mesh those bounds admit, training keeps >= 50 % of its rate without them once their
first ``BURST_S`` of work is done (a client waits for its mesh: it has the worker first, with a
training step every ``max_train_gap_s`` still; medians of 1 s windows, the same planner load in
both phases) and another client's 1,000-point SDF
query keeps p50 <= 50 ms; the render or mesh still running at its deadline
(``engine.slow_query_timeout_s``) answers TIMEOUT and the worker stops working on it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmInvalidRequest, NgmTimeout
from tests.hardening.load_probe import Probe, build_map, p50_ms, rate_windows, wait_for

SLOW_TIMEOUT_S = 14.0
"""The service's deadline of mesh and render queries in these tests."""
WINDOW_S = 1.0
BURST_S = 2.0
"""``engine.slow_burst_s`` here: the first seconds of work a mesh or render gets the worker
for (a step every ``max_train_gap_s`` meanwhile); the share is measured after them."""


@pytest.fixture
def served(make_service, zrouter: str, frames: list[Any]):
    svc = make_service(engine={"slow_query_timeout_s": SLOW_TIMEOUT_S, "slow_burst_s": BURST_S})
    client = NgmClient.connect(zrouter, timeout_s=30.0)
    client.wait_until_ready(60.0)
    build_map(client, frames, svc)
    planner = NgmClient.connect(zrouter, timeout_s=10.0)
    yield svc, client, planner
    planner.close()
    client.close()


def test_stall_requests_beyond_the_cost_bound_are_refused_before_they_run(served, frames):
    svc, client, _ = served
    f = frames[0]
    t0 = time.monotonic()
    with pytest.raises(
        NgmInvalidRequest,
        match=r"intrinsics: a 2048x2048 render costs [\d,]+ pixel-samples .*limit of "
        r"67,108,864 \(engine.max_render_cost\)",
    ):
        client.render(f.T_W_C, f.intrinsics, 2048, 2048, outputs=("rgb", "depth", "normals"))
    with pytest.raises(
        NgmInvalidRequest,
        match=r"voxel_size_m, bounds: a 0.005 m mesh of the bounds within reach of the map's "
        r"fields \(.* m\^3\) is .* voxels, over this service's limit of 1,073,741,824 "
        r"\(engine.max_mesh_cells\)",
    ):
        client.mesh(0.005, bounds=([-1e6] * 3, [1e6] * 3))
    with pytest.raises(NgmInvalidRequest, match=r"voxel_size_m: a 0.005 m mesh of the space"):
        client.mesh(0.005)
    assert time.monotonic() - t0 < 5.0  # refused at once, not after minutes of work
    assert not svc.engine.slow_in_progress and svc.engine.depths().slow == 0
    view = client.render(f.T_W_C, f.intrinsics, 16, 12)  # what fits is served as before
    assert view.depth_m.shape == (12, 16)


def test_stall_training_and_sdf_go_on_during_a_maximal_render(served, frames):
    svc, client, planner = served
    f = frames[0]
    per_pixel = svc.engine.mapper.render_samples_per_ray()
    side = math.isqrt(svc.settings.engine.max_render_cost // per_pixel)  # the largest square

    def render() -> Any:
        return client.render(
            f.T_W_C, f.intrinsics, side, side, outputs=("rgb", "depth", "normals"), timeout_s=60
        )

    m = _measure(svc, planner, f, render, f"render {side}x{side}")
    assert isinstance(m["error"], NgmTimeout), m["error"]  # ~3 minutes of work: cut off
    _check(m)


def test_stall_training_and_sdf_go_on_during_a_maximal_mesh(served, frames):
    svc, client, planner = served
    over = svc.engine.mesh_cells(0.005) / svc.settings.engine.max_mesh_cells
    voxel = max(0.005, 0.005 * over ** (1 / 3) * 1.01)  # the finest voxel the bound admits
    m = _measure(
        svc,
        planner,
        frames[0],
        lambda: client.mesh(voxel, format="arrays", timeout_s=60),
        f"mesh {voxel * 1e3:.1f} mm",
    )
    assert m["error"] is None or isinstance(m["error"], NgmTimeout), m["error"]
    _check(m)


def _measure(svc: Any, planner: NgmClient, frame: Any, call: Callable[[], Any], what: str):
    """Idle phase, then the slow query's phase, both under the planner's load."""
    iterations = lambda: svc.engine.iterations  # noqa: E731
    outcome: dict[str, Any] = {"error": None}

    def run() -> None:
        try:
            outcome["result"] = call()
        except Exception as exc:  # judged by the test
            outcome["error"] = exc

    with Probe(planner, frame.T_W_C[:3, 3]) as probe:
        time.sleep(0.5)
        t_idle = time.monotonic()
        idle = rate_windows(iterations, 4, WINDOW_S)
        idle_lat = probe.latencies(t_idle, time.monotonic())
        caller = threading.Thread(target=run, daemon=True)
        submitted = time.monotonic()
        caller.start()
        wait_for(lambda: svc.engine.slow_in_progress, 10.0, f"the {what} to start")
        burst = rate_windows(iterations, int(BURST_S), WINDOW_S)  # it has the worker first
        t_busy, busy = time.monotonic(), []
        while len(busy) < 8 and time.monotonic() + WINDOW_S < submitted + SLOW_TIMEOUT_S - 0.5:
            rate = rate_windows(iterations, 1, WINDOW_S)[0]
            if not svc.engine.slow_in_progress:
                break  # finished: that window was partly idle
            busy.append(rate)
        busy_lat = probe.latencies(t_busy, time.monotonic())
        caller.join(SLOW_TIMEOUT_S + 30.0)
    assert not caller.is_alive(), f"the {what} was never answered"
    answered = time.monotonic()
    while svc.engine.slow_in_progress and time.monotonic() < answered + 5.0:
        time.sleep(0.02)  # its deadline passed: dropped at the next unit, not finished
    dropped_s = time.monotonic() - answered
    idle_rate, busy_rate = float(np.median(idle)), float(np.median(busy)) if busy else 0.0
    print(
        f"\n{what}: training {idle_rate:.1f} it/s idle, {sum(burst):.0f} steps in its first "
        f"{BURST_S:g} s, {busy_rate:.1f} it/s after "
        f"({busy_rate / max(idle_rate, 1e-9):.0%}, {len(busy)} windows); planner p50 "
        f"{p50_ms(idle_lat):.1f} ms idle, {p50_ms(busy_lat):.1f} ms during "
        f"({len(busy_lat)} queries, {len(probe.failures)} failed); {outcome['error']!r}, "
        f"worked on for {dropped_s:.2f} s after the answer"
    )
    return {
        **outcome,
        "idle": idle_rate,
        "busy": busy_rate,
        "burst_steps": round(sum(burst) * WINDOW_S),
        "windows": len(busy),
        "p50_ms": p50_ms(busy_lat),
        "queries": len(busy_lat),
        "failures": probe.failures,
        "dropped_s": dropped_s,
    }


def _check(m: dict[str, Any]) -> None:
    assert m["dropped_s"] < 3.0, m  # no work for a client that was answered TIMEOUT
    assert m["windows"] >= 3, "the slow query ended before it could be measured"
    assert m["busy"] >= 0.5 * m["idle"], m
    assert m["burst_steps"] >= BURST_S - 1, m  # a step every max_train_gap_s (1 s) in the burst
    assert m["p50_ms"] <= 50.0, m
    assert m["queries"] >= 10 and not m["failures"], m
