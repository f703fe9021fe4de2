"""Limits at the door (issue 16 findings 4 and 7) on a real ``ngm-service serve`` process.

- payload_limit: a 700 MiB junk status query is dropped by the router (``max_message_size``
  at the largest valid message) without the service's RSS growing by 100 MB, and the service
  answers afterwards; a 3 MiB status query (under the router's bound, over the key's) is
  refused with INVALID_REQUEST naming the size, before it is copied or decoded.
- flood: 150 idle TCP sockets on the router's port do not lock a valid client out (Zenoh's
  defaults, 100 pending handshakes for 10 s each, did).
"""

from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Any

import pytest

from ngm_client import NgmClient
from ngm_schemas import ENCODING, ErrorCode, ErrorReply, MapKeys, decode
from ngm_service.transport.service_process import ServiceProcess
from tests.hardening.serve_config import serve_config

CONFIG = serve_config()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.fixture(scope="module")
def served() -> Any:
    with ServiceProcess(config=CONFIG, prefix="ngm-door-") as svc:
        client, _ = svc.connect()
        yield svc, client
        client.close()


@pytest.mark.timeout(180)
def test_payload_limit_drops_a_700_mib_message_without_rss_growth(served: Any) -> None:
    svc, ngm = served
    pid = svc.proc.pid
    ngm.status()
    before = _rss_mb(pid)
    junk = bytes(700 << 20)
    replies = list(ngm.session.get(MapKeys().status, payload=junk, encoding=ENCODING, timeout=20.0))
    del junk
    time.sleep(1.0)
    grown = _rss_mb(pid) - before
    assert all(r.ok is None for r in replies), "a 700 MiB status query was answered"
    assert grown < 100.0, f"service RSS grew {grown:.0f} MB"
    assert ngm.status().ready

    three_mib = list(
        ngm.session.get(MapKeys().status, payload=bytes(3 << 20), encoding=ENCODING, timeout=10)
    )
    assert len(three_mib) == 1 and three_mib[0].err is not None
    err = decode(three_mib[0].err.payload.to_bytes(), ErrorReply)
    assert err.code is ErrorCode.INVALID_REQUEST and "3145728 bytes exceed" in err.message


@pytest.mark.timeout(120)
def test_flood_of_idle_sockets_does_not_lock_out_a_client(served: Any) -> None:
    svc, _ = served
    host, port = svc.endpoint.split("/", 1)[1].rsplit(":", 1)
    idle = []
    try:
        for _ in range(150):
            idle.append(socket.create_connection((host, int(port)), timeout=5.0))
        t0 = time.monotonic()
        with NgmClient.connect(svc.endpoint, connect_timeout_s=15.0, timeout_s=10.0) as ngm:
            assert ngm.status().ready
        took = time.monotonic() - t0
        print(f"\nflood: a client got in {took:.2f} s past 150 idle sockets")
        assert took < 10.0
    finally:
        for s in idle:
            s.close()


def test_the_router_refuses_oversized_messages_with_its_settings() -> None:
    from ngm_service.transport.limits import KEYFRAME_MAX_BYTES
    from ngm_service.transport.session import MAX_MESSAGE_BYTES, door_limits

    limits = door_limits()
    assert limits["transport/link/rx/max_message_size"] == MAX_MESSAGE_BYTES
    assert KEYFRAME_MAX_BYTES < MAX_MESSAGE_BYTES < 1 << 30  # the largest valid one fits
