"""Where compiled kernels are kept (``core.compile_cache``): the service's own folders under
the user cache unless the libraries' variables say otherwise, and the warm-up record."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from ngm_service.core import compile_cache as cc


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for var in cc.CACHE_VARIABLES.values():
        monkeypatch.delenv(var, raising=False)
    return monkeypatch


def test_caches_go_under_the_setting_and_are_made_private(clean_env, tmp_path: Path) -> None:
    cache = cc.use_kernel_cache(tmp_path / "c")
    root = tmp_path / "c" / "kernels"
    assert cache.root == root and cache.from_env == ()
    for name, var in cc.CACHE_VARIABLES.items():
        assert os.environ[var] == str(root / name) == str(cache.dirs[name])
        assert (root / name).is_dir() and (root / name).stat().st_mode & 0o077 == 0
    assert "numba " + str(root / "numba") in cache.describe()


def test_default_root_is_ngm_cache_dir_then_xdg(clean_env, tmp_path: Path) -> None:
    clean_env.setenv("NGM_CACHE_DIR", str(tmp_path / "ngm"))
    assert cc.cache_root() == tmp_path / "ngm" / "kernels"
    clean_env.delenv("NGM_CACHE_DIR")
    clean_env.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cc.cache_root() == tmp_path / "xdg" / "ngm" / "kernels"
    assert cc.cache_root(tmp_path / "set") == tmp_path / "set" / "kernels"


def test_a_variable_the_user_set_wins(clean_env, tmp_path: Path) -> None:
    clean_env.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    cache = cc.use_kernel_cache(tmp_path / "c")
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "mine")
    assert cache.from_env == ("torchinductor",)
    assert "(from TORCHINDUCTOR_CACHE_DIR)" in cache.describe()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "c" / "kernels" / "numba")


def test_an_unwritable_root_leaves_the_libraries_defaults(clean_env, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cache = cc.use_kernel_cache(blocker)
    assert cache.dirs == {}
    assert all(var not in os.environ for var in cc.CACHE_VARIABLES.values())


def test_kernels_cached_needs_both_numba_and_inductor_entries(clean_env, tmp_path) -> None:
    cc.use_kernel_cache(tmp_path)
    assert not cc.kernels_cached(tmp_path)
    (tmp_path / "kernels" / "numba" / "k.nbi").write_bytes(b"x")
    assert not cc.kernels_cached(tmp_path)
    (tmp_path / "kernels" / "torchinductor" / "fxgraph").mkdir()
    assert cc.kernels_cached(tmp_path)


def test_warm_up_record_round_trip_and_bad_files(tmp_path: Path) -> None:
    root = tmp_path / "kernels"
    assert cc.last_warm_up_s(root, "cpu/cpu/x/cold") is None
    cc.record_warm_up(root, "cpu/cpu/x/cold", 115.04)
    cc.record_warm_up(root, "cpu/cpu/x/warm", 9.5)
    assert cc.last_warm_up_s(root, "cpu/cpu/x/cold") == 115.04
    assert cc.last_warm_up_s(root, "cpu/cpu/x/warm") == 9.5
    assert [p.name for p in root.iterdir()] == ["warm_up.json"], "no temporary file left"
    (root / "warm_up.json").write_text("{not json")
    assert cc.last_warm_up_s(root, "cpu/cpu/x/warm") is None
    cc.record_warm_up(root, "k", 1.0)  # a broken record is replaced, not a failure
    assert cc.last_warm_up_s(root, "k") == 1.0
