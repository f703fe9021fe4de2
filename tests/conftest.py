"""Shared fixtures: a hermetic in-process Zenoh router on a free loopback port.

The router listens on ``tcp/127.0.0.1:0`` with multicast and gossip scouting off; the port it
bound is read from its admin space, so there is no race for a free port (notes/zenoh.md §2, §9).
``make_service`` starts the real service (real Mapper, engine and Zenoh server) on that router.
Every test gets a private ``NGM_CACHE_DIR``; ``shared`` gives paths under ../shared/data or skips.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from ngm_service.app import RunningService, start_service
from ngm_service.config import NgmSettings, load_settings
from ngm_service.core.compile_cache import use_kernel_cache
from ngm_service.transport.session import bound_locators, hermetic_config

# Compiled kernels: the user's kernel cache, fixed here before any test's private NGM_CACHE_DIR
# (below), so that this process and every `serve` it starts share them as a user's services
# do. A test of a first start unsets the variables for its service (bench.first_start).
use_kernel_cache()


@pytest.fixture
def zrouter() -> Iterator[str]:
    """Locator of a fresh in-process router, e.g. ``tcp/127.0.0.1:39061``."""
    router = zenoh.open(hermetic_config("router", listen=["tcp/127.0.0.1:0"], adminspace=True))
    try:
        locators = bound_locators(router)
        assert locators, "the router's admin space reported no locator"
        yield locators[0]
    finally:
        router.close()


@pytest.fixture
def zclient(zrouter: str) -> Iterator[Callable[[], zenoh.Session]]:
    """Factory of client sessions connected to ``zrouter`` (closed after the test)."""
    opened: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = zenoh.open(hermetic_config("client", connect=[zrouter], connect_timeout_ms=5000))
        opened.append(s)
        return s

    yield make
    for s in opened:
        s.close()


def tiny_settings(router: str, **sections: dict[str, Any]) -> NgmSettings:
    """cpu profile shrunk for tests: small training steps, no compile, client of ``router``."""
    base: dict[str, dict[str, Any]] = {
        "transport": {"mode": "client", "connect": [router], "listen": []},
        "training": {"fields_per_step": 2, "rays_per_field": 64, "iterations_per_frame": 1},
        "engine": {"status_interval_s": 60.0},
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    settings = load_settings("cpu", device="cpu", torch_threads=1)
    update = {}
    for name, values in base.items():
        section = getattr(settings, name)
        update[name] = section.model_validate({**section.model_dump(), **values})
    map_cfg = settings.map
    update["map"] = map_cfg.model_copy(
        update={"encoding": map_cfg.encoding.model_copy(update={"compile": "off"})}
    )
    return settings.model_copy(update=update)


@pytest.fixture
def make_service(zrouter: str) -> Iterator[Callable[..., RunningService]]:
    """Factory: start a service on the test router (stopped after the test)."""
    started: list[RunningService] = []

    def make(**sections: dict[str, Any]) -> RunningService:
        svc = start_service(tiny_settings(zrouter, **sections))
        started.append(svc)
        return svc

    yield make
    for svc in started:
        svc.close()


@pytest.fixture(scope="session")
def frames() -> list[Any]:
    """Six small frames of the synthetic room (64x48), ground-truth poses."""
    from ngm_service.datasets import open_dataset

    ds = open_dataset("synthetic:room?frames=6&width=64&height=48")
    return [ds[i] for i in range(len(ds))]


# -- data: the shared samples and a private render cache ------------------------------

SHARED = Path(
    os.environ.get("NGM_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch):
    """Renders and generated meshes go to a temporary cache, never to the user's."""
    monkeypatch.setenv("NGM_CACHE_DIR", str(tmp_path_factory.mktemp("ngm-cache")))


@pytest.fixture
def shared() -> Callable[..., Path]:
    """``shared("replica_office0", "office0")``: a path under ../shared/data, or skip."""

    def get(*parts: str) -> Path:
        path = SHARED.joinpath(*parts)
        if not path.exists():
            pytest.skip(f"shared data not available: {path}")
        return path

    return get
