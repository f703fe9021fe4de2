"""``ngm-service warm-up``: compiles a profile's kernels into the kept cache and says how long;
a second run (a new container on the same cache) loads every torch graph instead of
compiling it, and the record it leaves gives a warming service its estimate."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ngm_service.core.compile_cache import last_warm_up_s

pytestmark = pytest.mark.slow

SETTINGS = {"device": "cpu", "training": {"fields_per_step": 2, "rays_per_field": 64}}


def _warm_up(tmp_path: Path, config: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"}
    env["NGM_CACHE_DIR"] = str(tmp_path / "cache")  # numba: the user's kernels (conftest)
    out = subprocess.run(
        [sys.executable, "-m", "ngm_service", "warm-up", "--config", str(config), "--json"],
        env=env, capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "ngm-service warm-up: torch kernels:" in out.stderr
    return json.loads(out.stdout)


def test_warm_up_fills_the_cache_and_a_second_run_loads_it(tmp_path: Path) -> None:
    config = tmp_path / "settings.yaml"
    config.write_text(yaml.safe_dump(SETTINGS))
    first = _warm_up(tmp_path, config)
    inductor = tmp_path / "cache" / "kernels" / "torchinductor"
    assert first["cache"]["torchinductor"] == str(inductor) and any(inductor.iterdir())
    assert first["compile_active"] and first["torch_graphs_compiled"] > 0
    assert first["total_s"] >= first["torch_s"] > 0
    second = _warm_up(tmp_path, config)
    assert second["torch_graphs_compiled"] == 0, second
    assert second["torch_graphs_cached"] >= first["torch_graphs_compiled"]
    records = json.loads((inductor.parent / "warm_up.json").read_text())
    cold = [k for k in records if k.endswith("/cold")]
    assert len(cold) == 1 and cold[0].startswith("cpu/cpu/"), records
    assert last_warm_up_s(inductor.parent, cold[0]) == pytest.approx(first["total_s"], abs=0.01)
