"""Listening beyond loopback needs authentication, or ``--insecure`` said out loud (issue:
security item 8: the Docker image listened on 0.0.0.0 without auth, with only a warning).

No test here listens beyond loopback: the refusals happen before any socket is opened, and
``--insecure`` is checked on the settings it produces.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ngm_service.app import apply_serve_args, start_service
from ngm_service.cli import _parser
from ngm_service.config import load_settings
from ngm_service.transport.security import (
    AuthConfig,
    InsecureListenError,
    TlsConfig,
    check_endpoints,
    exposed_endpoints,
    refuse_unauthenticated,
)
from tests.conftest import tiny_settings


def test_loopback_and_local_sockets_are_not_exposed() -> None:
    local = ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:0", "udp/127.0.0.5:1",
             "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/ngm.sock"]  # fmt: skip
    assert exposed_endpoints(local) == []
    wide = ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tls/192.168.1.5:7447", "tcp/robot.local:1"]
    assert exposed_endpoints(wide) == wide


def test_refused_beyond_loopback_without_auth(tmp_path: Path) -> None:
    with pytest.raises(InsecureListenError) as err:
        refuse_unauthenticated(["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447"], None)
    message = str(err.value)
    assert "tcp/0.0.0.0:7447" in message and "tcp/127.0.0.1:7447 " not in message
    assert "--insecure" in message and "transport.auth.dictionary_file" in message
    with pytest.raises(InsecureListenError):  # a user/password to join others is not auth
        refuse_unauthenticated(["tcp/0.0.0.0:1"], AuthConfig(user="u", password="p"))
    refuse_unauthenticated(["tcp/127.0.0.1:7447"], None)
    refuse_unauthenticated(["tcp/0.0.0.0:1"], AuthConfig(dictionary_file=tmp_path / "users"))
    refuse_unauthenticated(["tcp/0.0.0.0:1"], AuthConfig(insecure=True))
    mtls = TlsConfig(listen_certificate=tmp_path / "c", listen_private_key=tmp_path / "k",
                     root_ca_certificate=tmp_path / "ca", enable_mtls=True)  # fmt: skip
    refuse_unauthenticated(["tls/0.0.0.0:1"], None, mtls)


def test_insecure_warns(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, "ngm_service.transport.security"):
        check_endpoints(["tcp/0.0.0.0:7447"], AuthConfig(insecure=True))
    assert "without authentication (--insecure)" in caplog.text
    assert "without TLS" in caplog.text


def test_start_service_refuses_before_anything_starts() -> None:
    settings = tiny_settings(
        "tcp/127.0.0.1:1",
        transport={"mode": "router", "listen": ["tcp/0.0.0.0:0"], "connect": []},
    )
    with pytest.raises(InsecureListenError, match=r"tcp/0\.0\.0\.0:0"):
        start_service(settings)


def test_insecure_flag_and_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NGM_TRANSPORT__AUTH", '{"user": "svc", "password": "pw-kept-1"}')
    args = _parser().parse_args(["serve", "--listen", "tcp/0.0.0.0:7447", "--insecure"])
    settings = apply_serve_args(args, load_settings())
    auth = settings.transport.auth
    assert auth is not None and auth.insecure and auth.user == "svc"
    assert auth.secret() == "pw-kept-1"
    refuse_unauthenticated(settings.transport.listen, auth)

    monkeypatch.delenv("NGM_TRANSPORT__AUTH")
    monkeypatch.setenv("NGM_TRANSPORT__AUTH__INSECURE", "true")
    assert load_settings().transport.auth == AuthConfig(insecure=True)
    plain = apply_serve_args(_parser().parse_args(["serve"]), load_settings(profile="cpu"))
    assert plain.transport.auth == AuthConfig(insecure=True)


@pytest.mark.parametrize("how", ["flag", "env"])
def test_serve_exits_2_naming_the_endpoint_and_the_fix(how: str, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "ngm_service", "serve", "--device", "cpu"]
    env = dict(os.environ)
    if how == "flag":
        cmd += ["--listen", "tcp/0.0.0.0:0"]
    else:  # the way the Docker image sets it
        env["NGM_TRANSPORT__LISTEN"] = '["tcp/0.0.0.0:0"]'
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=90, env=env)
    assert done.returncode == 2, done.stderr[-3000:]
    assert "refusing to listen on tcp/0.0.0.0:0 without authentication" in done.stderr
    assert "--insecure" in done.stderr and "dictionary_file" in done.stderr
    assert "Traceback" not in done.stderr
