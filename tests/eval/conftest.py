"""Fixtures: a private NGM_CACHE_DIR for every test, and access to ../shared/data when present."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

SHARED = Path(
    os.environ.get("NGM_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")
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
