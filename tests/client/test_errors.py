"""Every error code the service can produce arrives as the right client exception."""

from __future__ import annotations

import threading
import time
from typing import Any

import msgpack
import numpy as np
import pytest

from ngm_client import (
    NgmBusy,
    NgmClient,
    NgmError,
    NgmInvalidRequest,
    NgmNotReady,
    NgmTimeout,
    NgmUnavailable,
    NgmUnsupportedVersion,
)
from ngm_client import _transport as zt
from ngm_schemas import SCHEMA_VERSION, MapKeys, NDArrayMsg

KEYS = MapKeys()


def _raw(ngm: NgmClient, key: str, obj: Any, timeout_s: float = 10.0) -> bytes:
    payload = obj if isinstance(obj, bytes) else msgpack.packb(obj, use_bin_type=True)
    return zt.request(ngm.session, key, payload, timeout_s=timeout_s, priority=zt.PRIORITY_QUERY)


def _points(n: int, shape: tuple[int, ...] | None = None) -> dict[str, Any]:
    arr = np.zeros((n, 3), np.float32)
    msg = NDArrayMsg.from_numpy(arr).model_dump()
    if shape is not None:
        msg["shape"] = list(shape)
    return msg


@pytest.fixture
def ready(make_service, zrouter: str):
    def make(**sections: Any) -> NgmClient:
        make_service(**sections)
        client = NgmClient.connect(zrouter, timeout_s=20.0, ingest_retries=1)
        client.wait_until_ready(30.0)
        opened.append(client)
        return client

    opened: list[NgmClient] = []
    yield make
    for c in opened:
        c.close()


def test_invalid_payloads_raise_invalid_request_naming_the_field(ready) -> None:
    ngm = ready()
    with pytest.raises(NgmInvalidRequest, match="payload"):
        _raw(ngm, KEYS.sdf, b"\xc1 not msgpack")
    with pytest.raises(NgmInvalidRequest, match="points"):
        _raw(ngm, KEYS.sdf, {"schema_version": SCHEMA_VERSION, "points": _points(4, (2, 2))})
    with pytest.raises(NgmInvalidRequest, match="keyframe_id"):
        _raw(ngm, KEYS.keyframe, {"schema_version": SCHEMA_VERSION, "keyframe_id": -1})


def test_client_side_validation_raises_invalid_request(ready) -> None:
    ngm = ready()
    with pytest.raises(NgmInvalidRequest, match="points"):
        ngm.sdf(np.full((2, 3), np.nan))


def test_service_limits_raise_invalid_request(ready) -> None:
    ngm = ready(transport={"max_query_points": 1000})
    with pytest.raises(NgmInvalidRequest, match="limit of 1000"):
        ngm.sdf(np.zeros((1001, 3)))


def test_other_schema_version_raises_unsupported_version(ready) -> None:
    ngm = ready()
    with pytest.raises(NgmUnsupportedVersion):
        _raw(ngm, KEYS.sdf, {"schema_version": SCHEMA_VERSION + 1, "points": _points(1)})
    with pytest.raises(NgmUnsupportedVersion):
        _raw(ngm, KEYS.status, {"schema_version": 0})


def test_save_without_data_dir_raises_not_ready(ready) -> None:
    with pytest.raises(NgmNotReady, match="data dir"):
        ready().save()


def test_full_queue_raises_busy(ready) -> None:
    ngm = ready(engine={"query_queue_size": 1}, transport={"sdf_receive_threads": 6})
    pts = np.random.default_rng(0).uniform(-2, 2, (200_000, 3)).astype(np.float32)
    seen: list[type] = []

    def hammer() -> None:
        for _ in range(3):
            try:
                ngm.sdf(pts, timeout_s=30.0)
                seen.append(type(None))
            except NgmError as exc:
                seen.append(type(exc))

    threads = [threading.Thread(target=hammer) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120.0)
    assert NgmBusy in seen, seen
    assert set(seen) <= {NgmBusy, type(None)}


def test_engine_deadline_raises_timeout(make_service, zrouter: str) -> None:
    make_service(engine={"query_timeout_s": 1e-6}, transport={"map_id": "late"})
    with NgmClient.connect(zrouter, "late") as ngm:
        deadline = time.monotonic() + 20.0
        while True:
            try:
                ngm.sdf(np.zeros((1, 3)), timeout_s=5.0)
            except NgmUnavailable:  # its queryable is not declared yet
                assert time.monotonic() < deadline
                time.sleep(0.05)
                continue
            except NgmTimeout:
                break
            pytest.fail("a query with a past deadline was answered")


def test_no_service_raises_unavailable(zrouter: str) -> None:
    with NgmClient.connect(zrouter, ingest_retries=2, backoff_s=0.01) as ngm:
        with pytest.raises(NgmUnavailable):
            ngm.status(timeout_s=1.0)
        with pytest.raises(NgmUnavailable):
            ngm.add_keyframe(
                0,
                np.zeros((4, 4, 3), np.uint8),
                np.ones((4, 4), np.float32),
                {"fx": 4, "fy": 4, "cx": 1.5, "cy": 1.5, "width": 4, "height": 4},
                np.eye(4),
            )


def test_no_router_raises_unavailable() -> None:
    with pytest.raises(NgmUnavailable):
        NgmClient.connect("tcp/127.0.0.1:1", connect_timeout_s=0.3)
