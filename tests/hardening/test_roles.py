"""Roles per map and impostors under Zenoh access control (issue 16: "Only the service
answers", "Roles per map"), on a real service whose embedded router authenticates users.

Users ``reader``, ``writer``, ``admin`` hold the roles of ``transport.access``; ``mallory``
can log in but holds none. A reader may query but not write or reset; a writer may write but
not reset; an admin may do all three. mallory's queryable on the SDF key never receives a
client's query and her service token is never seen, so clients discover only the service.
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from ngm_client import NgmClient, NgmUnavailable
from ngm_schemas import MapKeys
from ngm_service.app import start_service
from ngm_service.cli import main as cli_main
from ngm_service.transport.service_process import free_loopback_port
from ngm_service.transport.session import hermetic_config
from tests.conftest import tiny_settings

USERS = {"reader": "r-pw", "writer": "w-pw", "admin": "a-pw", "mallory": "m-pw"}
ACCESS = {
    "readers": {"users": ["reader"]},
    "writers": {"users": ["writer"]},
    "admins": {"users": ["admin"]},
}
POINTS = np.zeros((4, 3), np.float32)


@pytest.fixture
def service(tmp_path: Path) -> Any:
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    settings = tiny_settings(
        "tcp/127.0.0.1:1",
        transport={
            "mode": "router",
            "listen": ["tcp/127.0.0.1:0"],
            "connect": [],
            "auth": {"dictionary_file": str(users)},
            "access": ACCESS,
        },
        engine={"mode": "continuous", "ack": "accepted"},
    )
    svc = start_service(settings)
    yield svc
    svc.close()


def _client(svc: Any, user: str, **kwargs: Any) -> NgmClient:
    return NgmClient.connect(
        svc.endpoint, user=user, password=USERS[user], timeout_s=3.0, ingest_retries=1, **kwargs
    )


def _send(ngm: NgmClient, kid: int, frame: Any) -> Any:
    return ngm.add_keyframe(kid, frame.rgb, frame.depth_m, frame.intrinsics, frame.T_W_C)


@pytest.mark.timeout(120)
def test_role_reader_writer_admin(service: Any, frames: list[Any]) -> None:
    with _client(service, "writer") as writer:
        writer.wait_until_ready(30.0)
        assert not _send(writer, 0, frames[0]).duplicate
        with pytest.raises(NgmUnavailable, match="access control"):
            writer.reset()
        with _client(service, "reader") as reader:
            assert reader.sdf(POINTS).sdf_m.shape == (4,)
            assert reader.status().ready
            with pytest.raises(NgmUnavailable, match="access control"):
                _send(reader, 1, frames[1])
            with pytest.raises(NgmUnavailable):
                reader.update_graph(1, {0: frames[0].T_W_C})
            with pytest.raises(NgmUnavailable):
                reader.reset()
            deadline = time.monotonic() + 20
            while reader.status().keyframes < 1:  # the writer's keyframe; none of the reader's
                assert time.monotonic() < deadline
                time.sleep(0.05)
            time.sleep(0.3)
            assert reader.status().keyframes == 1
    with _client(service, "admin") as admin:
        assert admin.reset().kind == "reset"
        assert admin.status().keyframes == 0


@pytest.mark.timeout(120)
def test_impostor_under_acl_never_receives_a_query(service: Any, frames: list[Any]) -> None:
    keys = MapKeys()
    with _client(service, "mallory") as mallory, _client(service, "reader") as reader:
        received: list[Any] = []
        impostor = mallory.session.declare_queryable(
            keys.sdf, lambda q: (received.append(q), q.reply(q.key_expr, b"lie")), complete=True
        )
        token = mallory.session.liveliness().declare_token(keys.service("f" * 32))
        reader.wait_until_ready(30.0)
        for _ in range(10):
            assert reader.sdf(POINTS).sdf_m.shape == (4,)
        assert received == []  # the router never routed a query to her
        found = [str(r.ok.key_expr) for r in reader.session.liveliness().get(keys.services)]
        assert found == [keys.service(str(service.session.zid()))]
        impostor.undeclare()
        token.undeclare()


@pytest.mark.timeout(120)
def test_role_service_behind_an_external_router(tmp_path: Path, frames: list[Any]) -> None:
    """``ngm-service acl``'s block on an external router: the service joins as user
    ``ngm-service`` (role services) and serves; a reader queries; mallory cannot serve."""
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in {**USERS, "ngm-service": "s-pw"}.items()))
    roles = tmp_path / "roles.yaml"
    roles.write_text(
        json.dumps(
            {
                "transport": {
                    "mode": "client",
                    "connect": ["tcp/127.0.0.1:7447"],
                    "access": {**ACCESS, "services": {"users": ["ngm-service"]}},
                }
            }
        )
    )
    out = tmp_path / "acl.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli_main(["acl", "--config", str(roles)]) == 0
    out.write_text(buf.getvalue())
    port = free_loopback_port()
    router = zenoh.open(
        hermetic_config(
            "router",
            listen=[f"tcp/127.0.0.1:{port}"],
            extra={
                "transport/auth/usrpwd/dictionary_file": str(users),
                **json.loads(out.read_text()),
            },
        )
    )
    endpoint = f"tcp/127.0.0.1:{port}"
    settings = tiny_settings(
        endpoint,
        transport={"auth": {"user": "ngm-service", "password": "s-pw"}},
        engine={"mode": "continuous", "ack": "accepted"},
    )
    svc = start_service(settings)
    try:
        with NgmClient.connect(endpoint, user="writer", password=USERS["writer"]) as writer:
            writer.wait_until_ready(30.0)
            assert not _send(writer, 0, frames[0]).duplicate
            assert writer.sdf(POINTS).sdf_m.shape == (4,)
        with _client_at(endpoint, "mallory") as mallory:
            got: list[Any] = []
            qbl = mallory.session.declare_queryable(
                MapKeys().sdf, lambda q: got.append(q), complete=True
            )
            with NgmClient.connect(endpoint, user="reader", password=USERS["reader"]) as reader:
                for _ in range(5):
                    assert reader.sdf(POINTS).sdf_m.shape == (4,)
            assert got == []
            qbl.undeclare()
    finally:
        svc.close()
        router.close()


def _client_at(endpoint: str, user: str) -> NgmClient:
    return NgmClient.connect(endpoint, user=user, password=USERS[user], timeout_s=3.0)
