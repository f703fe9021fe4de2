"""The Docker files, read as the service reads them (no Docker needed): the images listen on
every interface, so their default command is refused without authentication; compose says
``--insecure`` out loud; the kernel cache (numba's is pickled) is off the shared ``/data``
volume and filled at build time; the replay container does not mount the service's data."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml

from ngm_service.app import apply_serve_args
from ngm_service.cli import _parser
from ngm_service.config import load_settings
from ngm_service.transport.security import InsecureListenError, refuse_unauthenticated

DOCKER = Path(__file__).resolve().parents[1] / "docker"
DOCKERFILES = ["Dockerfile.cpu", "Dockerfile.cuda"]


def _env(dockerfile: str) -> dict[str, str]:
    text = (DOCKER / dockerfile).read_text().replace("\\\n", " ")
    env = {}
    for line in text.splitlines():
        if line.startswith("ENV "):
            for name, value in re.findall(r"(\w+)=('[^']*'|\S+)", line[4:]):
                env[name] = value.strip("'")
    return env


def _cmd(dockerfile: str) -> list[str]:
    line = next(x for x in (DOCKER / dockerfile).read_text().splitlines() if x.startswith("CMD "))
    return json.loads(line[4:])


def _refused(args: list[str], env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> bool:
    for name, value in env.items():
        if name.startswith("NGM_"):
            monkeypatch.setenv(name, value)
    parsed = _parser().parse_args(args)
    settings = apply_serve_args(parsed, load_settings(parsed.profile, None, device="cpu"))
    tc = settings.transport
    try:
        refuse_unauthenticated(tc.listen, tc.auth, tc.tls)
    except InsecureListenError:
        return True
    return False


@pytest.mark.parametrize("dockerfile", DOCKERFILES)
def test_image_default_is_refused_without_auth(dockerfile: str, monkeypatch) -> None:
    env = _env(dockerfile)
    assert "0.0.0.0" in env["NGM_TRANSPORT__LISTEN"]
    assert _refused(_cmd(dockerfile), env, monkeypatch)
    auth = '{"dictionary_file": "/run/secrets/ngm_users"}'
    assert not _refused(_cmd(dockerfile), {**env, "NGM_TRANSPORT__AUTH": auth}, monkeypatch)


@pytest.mark.parametrize("dockerfile", DOCKERFILES)
def test_kernel_cache_is_off_the_data_volume_and_filled_at_build(dockerfile: str) -> None:
    env = _env(dockerfile)
    cache = env["NGM_CACHE_DIR"]
    assert not cache.startswith("/data"), cache
    assert cache.startswith("/home/ngm/")
    assert "NUMBA_CACHE_DIR" not in env, "the kernel cache folder is the service's own"
    lines = (DOCKER / dockerfile).read_text().splitlines()
    runs = [i for i, x in enumerate(lines) if x.startswith("RUN ngm-service warm-up")]
    user = next(i for i, x in enumerate(lines) if x.startswith("USER "))
    assert runs and runs[0] > user, "warm-up runs at build time, as the service's user"
    args = _parser().parse_args(lines[runs[0]].split()[2:])
    assert args.command == "warm-up" and args.device == "cpu"


def test_compose_says_insecure_and_keeps_the_data_to_the_service(monkeypatch) -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    ngm, replay = compose["services"]["ngm"], compose["services"]["replay"]
    assert "--insecure" in ngm["command"]
    assert not _refused(ngm["command"], _env("Dockerfile.cpu"), monkeypatch)
    data_volume = next(v.split(":")[0] for v in ngm["volumes"] if v.endswith(":/data"))
    assert not any(v.split(":")[0] == data_volume for v in replay.get("volumes", []))
    cache = _env("Dockerfile.cpu")["NGM_CACHE_DIR"]
    assert any(v.endswith(f":{cache}") for v in ngm["volumes"])
    assert not any(cache in v for v in replay.get("volumes", []))
