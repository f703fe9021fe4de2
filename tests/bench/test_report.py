"""benchmarks/report.py: tables, provenance, plots, and "not measured yet" for missing kinds."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

pytest.importorskip("matplotlib")

from ngm_service.bench.baselines.results import append_result

ROOT = Path(__file__).resolve().parents[2]


def _report() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ngm_report", ROOT / "benchmarks" / "report.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fill(results: Path) -> None:
    scene = "replica:office0"
    for voxel, f1, ms in ((0.01, 0.99, 30.0), (0.02, 0.98, 9.0), (0.04, 0.9, 3.0)):
        rec = {"method": "tsdf", "mode": "quality", "scene": scene, "voxel_m": voxel}
        rec |= {"f1_5cm": f1, "integrate_ms_per_frame": ms, "device": "cpu", "n_frames": 200}
        append_result("tsdf", rec, results)
    append_result(
        "quality",
        {"profile": "cpu", "scene": scene, "f1_5cm": 0.95, "train_s": 40.0, "frames": 100}
        | {"device": "cpu", "command": "ngm-bench quality --profile cpu", "poses": "gt"},
        results,
    )
    series = [{"frame": i, "f1_5cm": 0.9 - 0.01 * i} for i in range(5)]
    loop = {"scene": "synthetic:apartment", "mode": "loop", "loop_frame": 3, "series": series}
    append_result(
        "tsdf",
        loop
        | {"method": "tsdf", "f1_drifted": 0.6, "f1_after_update": 0.6}
        | {"f1_reintegrated": 0.95, "reintegrate_s": 12.5, "device": "cpu"},
        results,
    )
    append_result(
        "loop",
        loop | {"method": "ours", "f1_drifted": 0.6, "f1_after_update": 0.9, "update_s": 0.01},
        results,
    )
    append_result("query", {"n_points": 1000, "p50_ms": 2.0, "latencies_ms": [1, 2, 2, 3]}, results)
    scale = [{"n_frames": n, "ms_per_frame": 50.0 + n / 1000} for n in (100, 200, 400)]
    append_result(
        "scale", {"method": "ours", "scene": "synthetic:apartment", "series": scale}, results
    )


def test_empty_results_say_not_measured_and_do_not_crash(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    (results / "2026-01-01-broken.json").write_text("{not json")
    text = _report().build_report(results, tmp_path / "docs" / "benchmarks.md")
    assert text.count("Not measured yet") == 6
    assert (tmp_path / "docs" / "benchmarks.md").read_text() == text
    assert not list((tmp_path / "docs" / "img").glob("*.png"))


def test_full_report_has_tables_provenance_and_plots(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _fill(results)
    newer = {"method": "tsdf", "mode": "quality", "scene": "replica:office0", "device": "cpu"}
    newer |= {"voxel_m": 0.02, "f1_5cm": 0.985, "integrate_ms_per_frame": 8.0, "n_frames": 200}
    append_result("tsdf", newer, results)
    out = tmp_path / "docs" / "benchmarks.md"
    rep = _report()
    assert rep.main(["--results", str(results), "--out", str(out)]) == 0
    text = out.read_text()
    assert (
        "| replica:office0 | tsdf | 2 cm | – | 200 | 0.985 | – | – | 8 |" in text
    )  # the newest record wins
    assert "0.98 |" not in text
    assert "| replica:office0 | ours | cpu | gt | 100 | 0.95 | – | – | 400 |" in text
    assert "| scene | method | profile / voxel | poses | frames | F1@5cm |" in text
    assert "| synthetic:apartment | tsdf | – | – | 0.6 | 0.6 | 0.95 | 12.5 |" in text
    assert "`ngm-bench quality --profile cpu`" in text and "- Machine: " in text
    assert "; device: cpu" in text and "Not measured yet" in text  # speed and GPU check
    assert "12.5" in text and "Loop closure" in text
    for png in ("f1_vs_time", "loop_f1", "query_latency", "scale"):
        assert f"](img/{png}.png)" in text
        assert (out.parent / "img" / f"{png}.png").stat().st_size > 1000


def test_results_files_are_plain_json_lists(tmp_path: Path) -> None:
    _fill(tmp_path)
    for path in tmp_path.glob("*.json"):
        assert isinstance(json.loads(path.read_text()), list)


GPU_CHECK = ROOT / "benchmarks" / "gpu_check.sh"


def _bash(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", *args], capture_output=True, text=True, timeout=120, check=False, env=env
    )


def test_gpu_check_syntax_and_cpu_fallback() -> None:
    assert _bash("-n", str(GPU_CHECK)).returncode == 0
    # An empty CUDA_VISIBLE_DEVICES hides any GPU, so the fallback path is taken everywhere.
    env = {**os.environ, "PYTHON": sys.executable, "CUDA_VISIBLE_DEVICES": ""}
    out = _bash(str(GPU_CHECK), "--no-record", env=env)
    assert out.returncode == 0, out.stderr
    rec = json.loads(out.stdout)
    assert rec["skipped"] is True and rec["reason"] and "skipped" in out.stderr


def test_gpu_check_cuda_path_with_fake_torch_and_bench(tmp_path: Path) -> None:
    """The CUDA branch end to end with a fake torch and a fake ngm-bench: parses the metrics."""
    (tmp_path / "py" / "torch").mkdir(parents=True)
    (tmp_path / "py" / "torch" / "__init__.py").write_text(
        "__version__ = '0.0+fake'\n"
        "class version:\n    cuda = '12.8'\n"
        "class cuda:\n"
        "    is_available = staticmethod(lambda: True)\n"
        "    get_device_name = staticmethod(lambda i: 'Fake GPU')\n"
    )
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python").write_text(  # runs Python with the fake torch; fakes pytest
        '#!/bin/bash\nif [[ "$1 $2" == "-m pytest" ]]; then echo "3 passed in 0.1s"; exit 0; fi\n'
        f'export PYTHONPATH={tmp_path / "py"}\nexec {sys.executable} "$@"\n'
    )
    (bin_dir / "ngm-bench").write_text(
        '#!/bin/bash\necho "device=$NGM_DEVICE $*" >&2\necho log line\n'
        'echo \'[{"fps": 12.5, "points_per_s": 1e6, "f1_5cm": 0.91}]\'\n'
    )
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PYTHON": str(bin_dir / "python"), "NGM_GPU_CHECK_TESTS_S": "60"}
    out = _bash(str(GPU_CHECK), "--no-record", env=env)
    rec = json.loads(out.stdout)
    assert rec["skipped"] is False and rec["gpu_name"] == "Fake GPU" and rec["device"] == "cuda"
    assert (rec["fps"], rec["points_per_s"], rec["f1_5cm"]) == (12.5, 1e6, 0.91), out.stderr
    assert (
        rec["quality_rc"] == 0
        and "device=cuda quality --profile paper --device cuda" in (rec["quality_stderr_tail"])
    )
    assert out.returncode == 0 and rec["pytest_rc"] == 0 and rec["pytest"] == "3 passed in 0.1s"
