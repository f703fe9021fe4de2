"""``ngm-service status`` and ``ngm-service serve`` as a user runs them."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys

from ngm_client import NgmClient
from ngm_service.cli import main


def test_status_command_prints_the_status_as_json(make_service, zrouter: str, capsys) -> None:
    make_service()
    assert main(["status", "--connect", zrouter, "--timeout", "10"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["map_id"] == "default" and status["ready"] is True


def test_status_command_without_service_fails_cleanly(zrouter: str, capsys) -> None:
    assert main(["status", "--connect", zrouter, "--timeout", "1"]) == 1
    assert "NgmUnavailable" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_runs_until_sigterm_and_checkpoints(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = {**os.environ, "NGM_MAP__ENCODING__COMPILE": "off", "NGM_TORCH_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "ngm_service",
        "serve",
        "--listen",
        endpoint,
        "--device",
        "cpu",
        "--data-dir",
        str(tmp_path),
        "--map-id",
        "proc",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with NgmClient.connect(endpoint, "proc", connect_timeout_s=60.0) as ngm:
            assert ngm.wait_until_ready(60.0).ready
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err
    assert "shutting down" in err and list((tmp_path / "checkpoints").glob("*.ngmc"))
