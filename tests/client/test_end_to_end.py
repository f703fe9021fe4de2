"""Every endpoint through ``ngm_client`` against a real service over loopback Zenoh."""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmNotReady, NgmUnavailable
from ngm_service.app import RunningService


def _send(ngm: NgmClient, frame: Any, keyframe_id: int) -> Any:
    return ngm.add_keyframe(
        keyframe_id,
        frame.rgb,
        frame.depth_m,
        frame.intrinsics,
        frame.T_W_C,
        timestamp_s=float(frame.timestamp_s),
    )


def _surface_points(frame: Any, n: int = 200) -> np.ndarray:
    K = frame.intrinsics
    v, u = np.nonzero(frame.depth_m > 0)
    pick = np.linspace(0, len(u) - 1, n).astype(int)
    z = frame.depth_m[v[pick], u[pick]]
    p_C = np.stack([(u[pick] - K.cx) / K.fx * z, (v[pick] - K.cy) / K.fy * z, z], axis=1)
    return (p_C @ frame.T_W_C[:3, :3].T + frame.T_W_C[:3, 3]).astype(np.float32)


def _eventually(check: Any, timeout_s: float = 10.0) -> None:
    """Acks come once ingest is accepted; wait (bounded) until the engine has applied it."""
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def _wait_trained(ngm: NgmClient, iterations: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while ngm.status().iterations < iterations:
        assert time.monotonic() < deadline, "the service did not train"
        time.sleep(0.1)


@pytest.fixture
def service(make_service) -> RunningService:
    return make_service()


@pytest.fixture
def ngm(service: RunningService, zrouter: str) -> Any:
    client = NgmClient.connect(zrouter, timeout_s=30.0)
    client.wait_until_ready(30.0)
    yield client
    client.close()


def test_every_endpoint_end_to_end(ngm: NgmClient, frames: list[Any]) -> None:
    events: list[Any] = []
    sub = ngm.subscribe_events(events.append)
    for i, frame in enumerate(frames[:3]):
        ack = _send(ngm, frame, i)
        assert (ack.kind, ack.id, ack.duplicate) == ("keyframe", i, False)
    ngm.send_frame_pose(frames[2].T_W_C, frame_index=2)

    moved = {i: f.T_W_C.copy() for i, f in enumerate(frames[:3])}
    moved[2][0, 3] += 0.05
    ack = ngm.update_graph(1, moved, edges=[(0, 2, "loop")])
    assert (ack.kind, ack.id, ack.duplicate) == ("graph", 1, False)

    # an ack means stored; the engine applies keyframes and graph updates in order, after it
    _eventually(lambda: ngm.status().last_graph_seq == 1, timeout_s=30.0)
    pts = _surface_points(frames[0])
    res = ngm.sdf(pts, with_grad=True, with_color=True)
    assert res.sdf_m.shape == (len(pts),) and res.observed.dtype == np.bool_
    assert res.grad.shape == (len(pts), 3) and res.color.shape == (len(pts), 3)
    assert res.observed.mean() > 0.5
    far = ngm.sdf(np.array([[100.0, 100.0, 100.0]]))
    assert not far.observed[0]

    _wait_trained(ngm, 10)
    arrays = ngm.mesh(0.25, format="arrays", timeout_s=120.0)
    assert arrays.num_vertices > 0 and arrays.num_faces == len(arrays.faces)
    ply = ngm.mesh(0.25, bounds=((-5, -5, -5), (5, 5, 5)), timeout_s=120.0)
    assert ply.data is not None and ply.data.startswith(b"ply")

    view = ngm.render(frames[0].T_W_C, frames[0].intrinsics, 16, 12)
    assert view.rgb.shape == (12, 16, 3) and view.depth_m.shape == (12, 16)

    _eventually(lambda: ngm.status().last_graph_seq == 1)
    status = ngm.status()
    assert status.ready and status.keyframes == 3
    with pytest.raises(NgmNotReady):  # this service has no data dir
        ngm.save()
    assert ngm.reset().kind == "reset"
    assert ngm.status().keyframes == 0

    deadline = time.monotonic() + 5.0
    while {"keyframe", "graph", "reset"} - {e.kind for e in events}:
        assert time.monotonic() < deadline, f"events seen: {[e.kind for e in events]}"
        time.sleep(0.02)
    sub.undeclare()


def test_duplicate_keyframes_and_graph_updates_are_idempotent(
    ngm: NgmClient, frames: list[Any]
) -> None:
    assert not _send(ngm, frames[0], 7).duplicate
    assert _send(ngm, frames[0], 7).duplicate
    poses = {7: frames[0].T_W_C}
    assert not ngm.update_graph(3, poses).duplicate
    assert ngm.update_graph(3, poses).duplicate
    _eventually(lambda: ngm.status().last_graph_seq == 3)
    assert ngm.status().keyframes == 1


def test_save_writes_a_checkpoint_with_a_data_dir(
    make_service, zrouter: str, frames, tmp_path
) -> None:
    make_service(storage={"data_dir": str(tmp_path)})
    with NgmClient.connect(zrouter, timeout_s=30.0) as ngm:
        ngm.wait_until_ready(30.0)
        _send(ngm, frames[0], 0)
        ack = ngm.save()
    assert ack.kind == "save" and ack.detail.endswith(".ngmc")
    assert "/" not in ack.detail, "the reply names the file, never a host path"
    assert (tmp_path / "checkpoints" / ack.detail).is_file()


def test_client_started_before_the_service_waits_and_connects(make_service, zrouter: str) -> None:
    got: dict[str, Any] = {}

    def wait() -> None:
        with NgmClient.connect(zrouter) as early:
            try:
                got["status"] = early.wait_until_ready(30.0)
            except NgmUnavailable as exc:  # reported below
                got["error"] = exc

    t = threading.Thread(target=wait)
    t.start()
    time.sleep(0.5)
    assert "status" not in got
    make_service()
    t.join(40.0)
    assert not t.is_alive()
    assert got.get("status") is not None and got["status"].ready, got


def test_client_started_before_the_router_waits_for_it(make_service) -> None:
    with socket.socket() as sock:  # a free port (tiny race; the service opens the router)
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    got: dict[str, Any] = {}

    def wait() -> None:
        with NgmClient.connect(endpoint, connect_timeout_s=30.0) as early:
            got["status"] = early.wait_until_ready(30.0)

    t = threading.Thread(target=wait)
    t.start()
    time.sleep(0.5)
    make_service(transport={"mode": "router", "listen": [endpoint], "connect": []})
    t.join(40.0)
    assert not t.is_alive() and got["status"].ready


def test_query_is_answered_while_the_service_trains(ngm: NgmClient, frames: list[Any]) -> None:
    for i, frame in enumerate(frames):
        _send(ngm, frame, i)
    pts = _surface_points(frames[0], 1000)
    start = ngm.status().iterations
    latencies = []
    t_end = time.monotonic() + 2.5  # > max_train_gap_s: training must interleave with queries
    while time.monotonic() < t_end or len(latencies) < 20:
        t0 = time.perf_counter()
        ngm.sdf(pts, timeout_s=10.0)
        latencies.append(time.perf_counter() - t0)
    end = ngm.status()
    assert end.iterations > start, "the service did not train during the queries"
    assert max(latencies) < 5.0


def test_unknown_map_is_unavailable(service: RunningService, zrouter: str) -> None:
    with NgmClient.connect(zrouter, "nobody") as ngm:
        with pytest.raises(NgmUnavailable):
            ngm.status(timeout_s=2.0)
        with pytest.raises(NgmUnavailable):
            ngm.wait_until_ready(0.5)
