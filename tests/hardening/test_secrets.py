"""Secrets stay secret (issue: security item 9): no password in any error or log line, and a
password file that other users may read is warned about.

A settings error used to print each raw input, so a bad ``auth`` section (in ``--config`` or
``NGM_TRANSPORT__AUTH``) printed its password; a YAML syntax error printed the line it was on.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from ngm_service.cli import main
from ngm_service.core.redact import MASK, RedactingFilter, redact, register_secret, scrub
from ngm_service.transport.security import AuthConfig, zenoh_settings

PASSWORD = "Xq7-redact-me-41"
"""Appears in no output of any test below."""


@pytest.fixture(autouse=True)
def _never_serve(monkeypatch) -> None:
    """Settings that load by mistake fail the test instead of starting a service."""

    def refuse(*_args, **_kwargs):
        raise AssertionError("the settings were accepted")

    monkeypatch.setattr("ngm_service.app.start_service", refuse)


def _write(tmp_path: Path, text: str) -> str:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return str(path)


BAD_FILES = {
    "unknown key": f"transport:\n  auth:\n    user: svc\n    password: {PASSWORD}\n    bogus: 1\n",
    "both passwords": (
        f"transport:\n  auth:\n    user: svc\n    password: {PASSWORD}\n    password_file: /x\n"
    ),
    "no user": f"transport:\n  auth:\n    password: {PASSWORD}\n",
    "password not a string": f"transport:\n  auth:\n    user: svc\n    password: [{PASSWORD}]\n",
    "typo of the key": f"transport:\n  auth:\n    user: svc\n    pasword: {PASSWORD}\n",
    "yaml syntax": f'transport:\n  auth:\n    user: svc\n    password: "{PASSWORD}\n    x: [1\n',
    "yaml mapping": f"transport:\n  auth:\n    user: svc\n    password: {PASSWORD}: x\n",
}

BAD_ENV = {
    "auth conflict": {
        "NGM_TRANSPORT__AUTH": json.dumps(
            {"user": "svc", "password": PASSWORD, "password_file": "/x"}
        )
    },
    "auth not json": {"NGM_TRANSPORT__AUTH": f'{{"user": "svc", "password": "{PASSWORD}", '},
    "auth extra key": {"NGM_TRANSPORT__AUTH": json.dumps({"user": "u", "pw": PASSWORD})},
    "transport json": {"NGM_TRANSPORT": json.dumps({"auth": {"password": PASSWORD}})},
    "transport not json": {"NGM_TRANSPORT": f'{{"auth": {{"password": "{PASSWORD}"'},
    "password with a bad user": {
        "NGM_TRANSPORT__AUTH__PASSWORD": PASSWORD,
        "NGM_TRANSPORT__AUTH__USER": "[1]",
        "NGM_TRANSPORT__AUTH__DICTIONARY_FILE": "[2]",
        "NGM_TRANSPORT__LISTEN": "not-a-list",
    },
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_redact_bad_config_file(case: str, tmp_path: Path, capsys) -> None:
    code = main(["serve", "--config", _write(tmp_path, BAD_FILES[case])])
    out = capsys.readouterr()
    assert code == 2
    assert "invalid settings" in out.err or "not valid YAML" in out.err, out.err
    assert PASSWORD not in out.out + out.err


@pytest.mark.parametrize("case", sorted(BAD_ENV))
def test_redact_bad_env_var(case: str, monkeypatch, capsys) -> None:
    for name, value in BAD_ENV[case].items():
        monkeypatch.setenv(name, value)
    code = main(["serve"])
    out = capsys.readouterr()
    assert code == 2 and "invalid settings" in out.err, out.err
    assert "transport" in out.err  # still says where
    assert PASSWORD not in out.out + out.err


def test_redact_bad_serve_option_with_a_password_set(tmp_path: Path, capsys) -> None:
    good = f"transport:\n  auth:\n    user: svc\n    password: {PASSWORD}\n"
    code = main(["serve", "--config", _write(tmp_path, good), "--map-id", "Not A Map Id!"])
    out = capsys.readouterr()
    assert code == 2 and "transport.map_id" in out.err, out.err
    assert PASSWORD not in out.out + out.err


def test_redact_keeps_what_helps(tmp_path: Path) -> None:
    given = {
        "user": "svc",
        "password": PASSWORD,
        "password_file": "/run/secrets/ngm_password",
        "dictionary_file": "/etc/ngm/users.txt",
        "pw": PASSWORD,
        "insecure": True,
    }
    assert redact(given, ("transport", "auth")) == {
        "user": "svc",
        "password": MASK,
        "password_file": "/run/secrets/ngm_password",
        "dictionary_file": "/etc/ngm/users.txt",
        "pw": MASK,
        "insecure": True,
    }
    assert redact({"listen": ["tcp/0.0.0.0:1"]}, ("transport",)) == {"listen": ["tcp/0.0.0.0:1"]}
    assert redact('{"auth": {"password": "x"}}', ("transport",)) == MASK
    assert redact("/etc/ngm/secrets/server.key", ("transport", "tls", "listen_certificate")) == (
        "/etc/ngm/secrets/server.key"
    )


def test_redact_filter_masks_messages_arguments_and_tracebacks() -> None:
    register_secret(PASSWORD)
    assert scrub(f"a {PASSWORD} b") == f"a {MASK} b"
    logger = logging.getLogger("tests.redact")
    logger.propagate = False
    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            lines.append(self.format(record))

    handler = Keep()
    handler.setFormatter(logging.Formatter("%(message)s"))
    handler.addFilter(RedactingFilter())
    logger.addHandler(handler)
    try:
        logger.warning("config %s", {"password": PASSWORD})
        logger.warning(f"inline {PASSWORD}")
        try:
            raise RuntimeError(f"zenoh said {PASSWORD}")
        except RuntimeError:
            logger.exception("cannot start")
    finally:
        logger.removeHandler(handler)
    text = "\n".join(lines)
    assert PASSWORD not in text and text.count(MASK) == 3, text
    assert "RuntimeError: zenoh said" in text


@pytest.mark.timeout(240)
def test_redact_log_of_a_start_with_auth(tmp_path: Path) -> None:
    """A real ``serve`` at DEBUG with a password in its settings and in the environment, and a
    client that authenticates: the password is nowhere in what it prints."""
    from ngm_client import NgmClient

    users = tmp_path / "users.txt"
    users.write_text(f"planner:{PASSWORD}\n")
    users.chmod(0o600)
    settings = {
        "log_level": "DEBUG",
        "transport": {
            "listen": ["tcp/127.0.0.1:0"],
            "auth": {"user": "svc", "password": PASSWORD, "dictionary_file": str(users)},
        },
        "engine": {"status_interval_s": 0.5},
    }
    config = tmp_path / "settings.yaml"
    config.write_text(yaml.safe_dump(settings))
    config.chmod(0o600)
    env = {**os.environ, "RUST_LOG": "debug", "NGM_TRANSPORT__AUTH__PASSWORD": PASSWORD}
    log = tmp_path / "service.log"
    cmd = [sys.executable, "-m", "ngm_service", "serve", "--config", str(config)]
    cmd += ["--device", "cpu", "--data-dir", str(tmp_path / "data")]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 180
        while "status: keyframes=" not in log.read_text(errors="replace"):
            assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
            assert time.monotonic() < deadline, "service did not come up"
            time.sleep(0.2)
        text = log.read_text(errors="replace")
        endpoint = text.split("endpoint ", 1)[1].split()[0]
        with NgmClient.connect(
            endpoint, connect_timeout_s=10.0, user="planner", password=PASSWORD
        ) as ngm:
            assert ngm.status().keyframes == 0
            assert ngm.save().detail.endswith(".ngmc")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = log.read_text(errors="replace")
    assert "ngm-service up" in text and "bye" in text, text[-3000:]
    assert PASSWORD not in text


def test_password_file_readable_by_others_is_warned(tmp_path: Path, caplog) -> None:
    pw = tmp_path / "pw"
    pw.write_text(f"{PASSWORD}\n")
    pw.chmod(0o644)
    auth = AuthConfig(user="svc", password_file=pw)
    with caplog.at_level(logging.WARNING, "ngm_service.transport.security"):
        assert auth.secret() == PASSWORD
    assert f"password file {pw} has mode 0644" in caplog.text
    assert f"chmod 600 {pw}" in caplog.text and "every user" in caplog.text
    assert PASSWORD not in caplog.text

    caplog.clear()
    pw.chmod(0o640)
    with caplog.at_level(logging.WARNING, "ngm_service.transport.security"):
        auth.secret()
    assert "its group may read it" in caplog.text

    caplog.clear()
    pw.chmod(0o600)
    users = tmp_path / "users.txt"
    users.write_text(f"planner:{PASSWORD}\n")
    users.chmod(0o600)
    with caplog.at_level(logging.WARNING, "ngm_service.transport.security"):
        zenoh_settings(None, AuthConfig(user="svc", password_file=pw, dictionary_file=users))
    assert caplog.text == ""

    users.chmod(0o604)
    with caplog.at_level(logging.WARNING, "ngm_service.transport.security"):
        zenoh_settings(None, AuthConfig(dictionary_file=users))
    assert f"password file {users}" in caplog.text and f"chmod 600 {users}" in caplog.text
