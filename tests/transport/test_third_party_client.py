"""A third-party Zenoh client (zenoh-cli, own environment) gets a msgpack StatusReply.

zenoh-cli is not a dependency of the project: install it in its own environment
(``python -m venv /opt/zcli && /opt/zcli/bin/pip install zenoh-cli``) and point
``NGM_ZENOH_CLI`` at its ``zenoh`` executable; without it this test is skipped.
"""

from __future__ import annotations

import base64
import os
import shutil
import subprocess

import pytest

from ngm_schemas import StatusReply, decode

CLI = os.environ.get("NGM_ZENOH_CLI") or shutil.which("zenoh")


@pytest.mark.skipif(CLI is None, reason="zenoh-cli not installed (set NGM_ZENOH_CLI)")
def test_zenoh_cli_gets_the_status(make_service, zrouter: str) -> None:
    make_service()
    out = subprocess.run(
        [
            CLI,
            "--mode",
            "client",
            "--connect",
            zrouter,
            "--cfg",
            "scouting/multicast/enabled:false",
            "get",
            "-s",
            "ngm/default/status",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    payloads = [line.rsplit(" ", 1)[-1] for line in out.splitlines() if line.strip()]
    assert payloads, out
    reply = decode(base64.b64decode(payloads[-1]), StatusReply)
    assert reply.map_id == "default" and reply.ready
