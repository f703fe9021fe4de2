"""A data dir that cannot hold the service's state: ``serve`` exits with code 2 and the reason
(not a traceback deep in start-up), before any session or engine starts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ngm_service.storage.data_dir import DataDirError, check_data_dir


def test_check_data_dir(tmp_path: Path) -> None:
    assert check_data_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert (tmp_path / "a" / "b").is_dir() and not list((tmp_path / "a" / "b").iterdir())
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(DataDirError, match=r"file: exists and is not a directory"):
        check_data_dir(afile)
    with pytest.raises(DataDirError, match=r"cannot be used \(Not a directory\)"):
        check_data_dir(afile / "sub")


def test_serve_exits_2_naming_the_data_dir(tmp_path: Path) -> None:
    afile = tmp_path / "state"
    afile.write_text("not a directory")
    cmd = [sys.executable, "-m", "ngm_service", "serve", "--data-dir", str(afile)]
    cmd += ["--listen", "tcp/127.0.0.1:0"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr[-2000:]
    assert f"data dir {afile}: exists and is not a directory" in done.stderr
    assert "Traceback" not in done.stderr
