"""Access control on loopback (issue 4 item 5): usrpwd authentication and TLS.

A service whose embedded router requires user/password refuses sessions without (or with wrong)
credentials, so such a client can neither query nor ingest (``NgmUnavailable``); one with them
can. With TLS, a client needs the CA of the router's certificate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmInvalidRequest, NgmUnavailable
from ngm_service.app import start_service
from ngm_service.transport.security import AuthConfig, TlsConfig, zenoh_settings
from ngm_service.transport.session import hermetic_config
from tests.conftest import tiny_settings
from tests.hardening.tls_certs import make_certs

USER, PASSWORD = "planner", "s3cret-pw"


def _service(tmp_path: Path, listen: str, **transport: Any) -> Any:
    users = tmp_path / "users.txt"
    users.write_text(f"{USER}:{PASSWORD}\nother:xyz\n")
    settings = tiny_settings(
        "tcp/127.0.0.1:1",
        transport={
            "mode": "router",
            "listen": [listen],
            "connect": [],
            "auth": {"dictionary_file": str(users)},
            **transport,
        },
    )
    return start_service(settings)


def _use(ngm: NgmClient, frame: Any) -> None:
    ngm.wait_until_ready(30.0)
    ack = ngm.add_keyframe(0, frame.rgb, frame.depth_m, frame.intrinsics, frame.T_W_C)
    assert ack.id == 0
    assert ngm.sdf(np.zeros((10, 3), np.float32)).sdf_m.shape == (10,)


def test_usrpwd_required(tmp_path: Path, frames: list) -> None:
    svc = _service(tmp_path, "tcp/127.0.0.1:0")
    try:
        ep = svc.endpoint
        with pytest.raises(NgmUnavailable):
            NgmClient.connect(ep, connect_timeout_s=1.0)
        with pytest.raises(NgmUnavailable):
            NgmClient.connect(ep, connect_timeout_s=1.0, user=USER, password="wrong")
        with pytest.raises(NgmInvalidRequest):
            NgmClient.connect(ep, connect_timeout_s=1.0, user=USER)
        with NgmClient.connect(ep, connect_timeout_s=5.0, user=USER, password=PASSWORD) as ngm:
            _use(ngm, frames[0])
    finally:
        svc.close()


def test_tls_and_usrpwd(tmp_path: Path, frames: list) -> None:
    certs = make_certs(tmp_path)
    if certs is None:
        pytest.skip("neither the cryptography package nor the openssl command is available")
    ca, cert, key = certs
    tls = {"root_ca_certificate": str(ca), "listen_certificate": str(cert),
           "listen_private_key": str(key)}  # fmt: skip
    svc = _service(tmp_path, "tls/127.0.0.1:0", tls=tls)
    try:
        ep = svc.endpoint
        assert ep.startswith("tls/")
        with pytest.raises(NgmUnavailable):  # no CA: the handshake fails
            NgmClient.connect(ep, connect_timeout_s=1.0, user=USER, password=PASSWORD)
        with pytest.raises(NgmUnavailable):  # plain TCP to a TLS port
            NgmClient.connect(ep.replace("tls/", "tcp/"), connect_timeout_s=1.0)
        with pytest.raises(NgmUnavailable):  # TLS but no credentials
            NgmClient.connect(ep, connect_timeout_s=1.0, root_ca_certificate=str(ca))
        with NgmClient.connect(
            ep, connect_timeout_s=5.0, user=USER, password=PASSWORD, root_ca_certificate=str(ca)
        ) as ngm:
            _use(ngm, frames[0])
    finally:
        svc.close()


def test_settings_map_to_valid_zenoh_keys(tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text("from-file\n")
    auth = AuthConfig(user="svc", password_file=pw, dictionary_file=tmp_path / "d")
    tls = TlsConfig(root_ca_certificate=tmp_path / "ca.pem", enable_mtls=False)
    keys = zenoh_settings(tls, auth)
    assert keys["transport/auth/usrpwd/password"] == "from-file"
    hermetic_config("client", connect=["tcp/127.0.0.1:1"], extra=keys)  # unknown keys raise
    with pytest.raises(ValueError):
        AuthConfig(user="svc")
    with pytest.raises(ValueError):
        TlsConfig(listen_certificate=tmp_path / "c.pem")


def test_tls_endpoint_needs_tls_settings() -> None:
    with pytest.raises(ValueError, match="tls"):
        tiny_settings(
            "tcp/127.0.0.1:1",
            transport={"mode": "router", "listen": ["tls/127.0.0.1:0"], "connect": []},
        )
