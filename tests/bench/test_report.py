"""benchmarks/report.py: tables, provenance, plots, and "not measured yet" for missing kinds."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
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


def _loop_record() -> dict:
    """A loop record with the fields ``ngm-bench loop`` writes (values made up, tmp dirs only)."""
    timeline = [
        {"keyframe": k, "phase": "drifted", "ours": 0.8, "single_field": 0.5, "tsdf": 0.7}
        for k in (10, 20)
    ]
    timeline += [
        {"keyframe": 30, "phase": "after_update", "ours": 0.9, "single_field": 0.4, "tsdf": 0.6},
        {"keyframe": 30, "phase": "after_steps", "ours": 0.92, "single_field": 0.45, "tsdf": 0.95},
    ]
    return {
        "bench": "loop",
        "scene": "synthetic:apartment?frames=31",
        "profile": "cpu",
        "device": "cpu",
        "update_apply_ms": 1.25,
        "ours": {"f1_gt": 0.93, "f1_drifted": 0.61, "f1_after_update": 0.9}
        | {"f1_after_steps": 0.92, "steps_after": 40, "after_steps_s": 12.0}
        | {"ratio_after_update_vs_gt": 0.9677, "train_s": 50.0},
        "tsdf": {"voxel_m": 0.02, "f1_gt": 0.96, "f1_ghosted": 0.6, "f1_reintegrated": 0.95}
        | {"reintegrate_s": 4.5},
        "single_field": {"f1_gt": 0.7, "f1_after_update": 0.4, "f1_equal_time": 0.45}
        | {"recover_s": 321.0, "curve": [[0.0, 0.4], [12.0, 0.45], [321.0, 0.67]]},
        "timeline": timeline,
        "time_to_consistent_ratio": 3600.0,
        "loop_frame": 30,
    }


def _speed_record() -> dict:
    training = {"fields_per_step": 8, "rays_per_field": 512, "points": 98304}
    training |= {"step_ms": 250.0, "points_per_s": 393216.0, "update_ms": 200.0}
    training |= {"step_cpu_ms": 400.0, "compile_active": True, "threads": 2}
    profile = {
        "device": "cpu",
        "training": training,
        "sdf": {"fields": 60, "compile_active": True}
        | {"sizes": [{"points": 1000000, "median_ms": 1620.0, "points_per_s": 617284.0}]},
        "ingest_640x480": {"keyframes": 8, "first_ms": 900.0, "first_fields_added": 16}
        | {"median_ms": 280.0, "median_cpu_ms": 250.0, "max_ms": 400.0, "fields": 30},
        "memory_per_field": {"params_kib": 516.6, "moments_kib": 1033.3, "slot_kib": 1550.2}
        | {"slot_mb": 1.5138},
    }
    graph = [
        {"fields": n, "keyframes": 200, "updates": 10, "moved": n, "median_ms": ms}
        | {"min_ms": ms / 2, "max_ms": ms * 2}
        for n, ms in ((100, 4.0), (1000, 14.0), (10000, 27.0))
    ]
    surface = [
        {"scene": "replica:office0", "fields": 55, "gt_area_m2": 101.2, "fields_per_m2": 0.5436}
        | {"mb_per_m2": {"cpu": 0.8228}}
    ]
    return {"bench": "speed", "device": "cpu", "profiles": {"cpu": profile}} | {
        "graph_update": graph,
        "surface": surface,
    }


def _scale_record() -> dict:
    series = [
        {"keyframe": k, "frame": 5 * k, "frame_s": 1.0 + 0.01 * (k % 3), "ingest_s": 0.1}
        | {"train_s": 0.9, "cpu_s": 0.5 if k <= 10 else 0.6, "rss_mb": 1200 + k}
        | {"bank_mb": 400.0, "store_mb": 0.5 * k}
        | {"fields": min(150, 10 * k)}
        for k in range(1, 41)
    ]
    from ngm_service.bench.scale import summarise

    return {
        "bench": "scale",
        "scene": "synthetic:apartment?frames=200",
        "profile": "cpu",
        "device": "cpu",
        "frames_per_lap": 200,
        "laps": 1,
        "keyframe_every": 5,
        "iterations_per_keyframe": 3,
        "truncated": False,
        "summary": summarise(series, 5),
        "series": series,
    }


def _query_record() -> dict:
    from ngm_service.transport.bench_query import _percentiles

    rng = np.random.default_rng(0)
    ingest = {"paced": _percentiles(rng.uniform(5, 20, 30))}
    sdf = {"1": _percentiles(rng.uniform(2, 30, 200)), "1000": _percentiles([4.0] * 20)}
    return {"endpoint": "tcp/127.0.0.1:7447", "device": "cpu", "mode": "continuous"} | {
        "ingest_640x480": ingest,
        "sdf": sdf,
    }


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
        | {"method": "tsdf", "voxel_m": 0.04, "f1_drifted": 0.6, "f1_after_update": 0.6}
        | {"f1_reintegrated": 0.95, "reintegrate_s": 12.5, "device": "cpu"},
        results,
    )
    append_result("loop", _loop_record(), results)
    append_result("speed", _speed_record(), results)
    append_result("query", _query_record(), results)
    append_result("scale", _scale_record(), results)
    append_result("live", _live_record(), results)
    summary = {"scenes": 1, "min_f1_5cm": 0.62, "min_f1_5cm_scene": "apartment2-seed0"}
    summary |= {"min_f1_5cm_settled": 0.81, "min_f1_5cm_settled_scene": "apartment2-seed0"}
    summary |= {"min_tsdf_f1_5cm": 0.97, "min_tsdf_f1_5cm_scene": "apartment2-seed0"}
    summary |= {"wall_s": 150.0, "budget_s": 1800.0, "skipped": [], "failed": []}
    summary["skipped"] = [{"scene": "office0", "reason": "data absent: ../shared/data/x"}]
    append_result("live_suite", summary, results)
    for name, end, settled in (("all levers", 0.975, 0.99), ("no prior", 0.05, 0.3)):
        rec = _live_record() | {"ablation": name, "end_f1_5cm": end, "settled_f1_5cm": settled}
        append_result("ablation", rec | {"stream_s": 10.0, "fields": 66}, results)
    append_result("soak", _soak_record(), results)


def _live_record() -> dict:
    """A ``live`` record with the fields the report reads (values made up)."""
    rec = {"method": "ours", "scene": "synthetic:apartment?rooms=2", "poses": "drift-closed"}
    rec |= {"suite_scene": "apartment2-seed0", "profile": "cpu", "device": "cpu", "rate": 30.0}
    rec |= {"frames": 300, "end_f1_5cm": 0.62, "settled_f1_5cm": 0.81, "end_mesh_s": 14.5}
    rec |= {"end_iterations": 185, "settled_iterations": 300, "settle_s": 10.0}
    rec |= {"end_field_steps_median": 11.5, "end_field_steps_min": 2}
    rec |= {"settled_field_steps_median": 20.0, "settled_field_steps_min": 9}
    rec |= {"map_mib_per_m2": 1.25, "tsdf": {"f1_5cm": 0.97, "f1_5cm_ghosted": 0.71}}
    return rec


def _soak_record() -> dict:
    """A ``soak`` record: made-up samples (the map grows until 20 s) through ``summarise``."""
    from ngm_service.transport.soak_monitor import summarise

    samples = [
        {"t_s": float(t), "rss_mb": 1000.0 + min(t, 20) * 10 + (t == 40) * 50, "fields": min(t, 20)}
        | {"keyframes": 5 * t, "acked": 5 * t + 2, "sdf_p50_ms": 15.0, "sdf_p99_ms": 60.0}
        | {"rss_hwm_mb": 1300.0, "field_bank_mb": 300.0, "keyframe_store_mb": 32.0}
        | {"checkpoints": min(3, t // 10), "checkpoint_seq": t // 10, "checkpoint_mb": 90.0}
        | {"wal_mb": 10.0 + t % 20, "wal_segments": 2, "spill_mb": 5.0}
        for t in range(0, 61, 5)
        ]  # fmt: skip
    timeline = {k: [row[k] for row in samples] for k in samples[0]}
    rec = {"bench": "soak", "target_s": 60.0, "seconds": 60.2, "clients": 8, "points": 1000}
    rec |= {"ingest_hz": 5.0, "queries": 9000, "sdf_p50_ms": 15.0, "sdf_p99_ms": 61.0}
    rec |= {"busy": 0, "errors": {}, "ingest_errors": {}, "wrong_answers": 0, "device": "cpu"}
    rec |= {"profile": "cpu", "wal_segments_deleted": 4, "timeline": timeline}
    rec["service_settings"] = {"storage": {"keyframe_ram_mb": 32.0, "wal_compaction": True}}
    return rec | summarise(samples)


def test_soak_summary_judges_rss_after_the_map_stopped_growing() -> None:
    rec = _soak_record()
    assert rec["map_stopped_growing_s"] == 20.0 and rec["rss_mb_at_growth_stop"] == 1200.0
    assert rec["rss_mb_max_after_growth"] == 1250.0
    assert rec["rss_max_over_start_after_growth"] == round(1250 / 1200, 3)
    assert rec["rss_peak_over_start_after_growth"] == round(1300 / 1200, 3)
    assert rec["checkpoints_written"] == 6 and rec["checkpoints_kept"] == 3
    assert rec["ingest_backlog_max"] == 2 and rec["wal_mb_max"] == 25.0


def test_empty_results_say_not_run_yet_and_do_not_crash(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    (results / "2026-01-01-broken.json").write_text("{not json")
    text = _report().build_report(results, tmp_path / "docs" / "benchmarks.md")
    for command in ("ngm-bench quality --scene SCENE", "ngm-bench loop", "ngm-bench speed"):
        assert f"_Not run yet: `{command}`._" in text
    for command in ("ngm-bench query --connect ENDPOINT", "ngm-bench scale"):
        assert f"_Not run yet: `{command}`._" in text
    assert "_Not run yet: `bash benchmarks/gpu_check.sh`._" in text
    assert "_Not run yet: `ngm-bench suite --json`._" in text
    assert (
        "_Not run yet: `ngm-bench ablation --scene SPEC [--poses gt|drift-closed] --json`._" in text
    )
    assert "_Not run yet: `ngm-bench soak --seconds 1800`._" in text
    assert "_Not run yet: `ngm-bench slam --scene" in text
    assert text.count("Not run yet") == 10
    assert "no GPU was lent" in text
    assert (tmp_path / "docs" / "benchmarks.md").read_text() == text
    assert not list((tmp_path / "docs" / "img").glob("*.png"))


def _slam_record(**change: object) -> dict:
    """A slam record with the fields ``ngm-bench slam`` writes (values made up)."""
    rec = {
        "bench": "slam", "scene": "synthetic:apartment?rooms=4&noise=1", "rate": None,
        "profile": "cpu", "ate_rmse_cm": 0.4, "ate_rmse_cm_before_closure": 1.0,
        "ate_pct_path": 0.03, "frames": 300, "frames_tracked": 300, "frames_skipped": 0,
        "frames_lost": 0, "keyframes": 70, "loop_closures_accepted": 1,
        "loop_closures_rejected": 20, "loop_closures_pruned": 0, "frontend_fps": 18.0,
        "f1_5cm": 0.97, "f1_5cm_gt_poses": 0.98,
    }  # fmt: skip
    return {**rec, **change}


def test_slam_rows_judge_each_bar_of_the_record(tmp_path: Path) -> None:
    """A record within every bar reads "yes"; each bar missed alone reads "no"."""
    from ngm_service.bench.report_slam import bar_met

    assert bar_met(_slam_record()) is True
    for miss in (
        {"ate_rmse_cm": 3.5, "ate_rmse_cm_before_closure": 9.0},  # over 3 cm
        {"ate_rmse_cm": 0.6},  # not 2x below before
        {"loop_closures_accepted": 0},
        {"f1_5cm": 0.9},  # under 0.95 x 0.98
        {"frames_lost": 1},
        {"frontend_fps": 12.0},
        {"frontend_fps": 9.0, "frontend_fps_alone": 14.0},
        {"rate": 30, "frames_tracked": 140},  # under half the frames at the rate
    ):
        assert bar_met(_slam_record(**miss)) is False, miss
    assert bar_met(_slam_record(rate=30, frames_tracked=160, frontend_fps=9.0)) is True
    assert bar_met(_slam_record(frontend_fps=9.0, frontend_fps_alone=16.0)) is True
    assert bar_met(_slam_record(f1_5cm=None)) is None
    results = tmp_path / "results"
    append_result("slam", _slam_record(), results)
    append_result("slam", _slam_record(rate=30, frames_tracked=140), results)
    text = _report().build_report(results, tmp_path / "benchmarks.md")
    section = text.split("## SLAM front-end")[1].split("\n## ")[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("| `synthetic:")]
    assert len(rows) == 2
    assert "1.00 → 0.40" in rows[0] and rows[0].endswith("| yes |")
    assert "| 30 |" in rows[1] and rows[1].endswith("| no |")


def test_full_report_has_tables_provenance_and_plots(tmp_path: Path) -> None:
    results = tmp_path / "results"
    _fill(results)
    newer = {"method": "tsdf", "mode": "quality", "scene": "replica:office0", "device": "cpu"}
    newer |= {"voxel_m": 0.02, "f1_5cm": 0.985, "integrate_ms_per_frame": 8.0, "n_frames": 200}
    append_result("tsdf", newer, results)
    append_result("slam", _slam_record(), results)
    out = tmp_path / "docs" / "benchmarks.md"
    rep = _report()
    assert rep.main(["--results", str(results), "--out", str(out)]) == 0
    text = out.read_text()
    assert (
        "| replica:office0 | tsdf | 2 cm | – | 200 | 0.985 | – | – | 8 |" in text
    )  # the newest record wins
    assert "| 0.98 |" not in text
    assert "| replica:office0 | ours | cpu | gt | 100 | 0.95 | – | – | 400 |" in text
    assert "| scene | method | profile / voxel | poses | frames | F1@5cm |" in text
    assert "`ngm-bench quality --profile cpu`" in text and "- Machine: " in text
    assert "; device: cpu" in text and "Not run yet" in text  # GPU check only
    assert text.count("Not run yet") == 1 and "no GPU was lent" in text
    # live: first, one row per scene, the suite's worst scene and what it skipped
    assert text.index("## Live: what a user sees") < text.index("## Quality")
    assert (
        "| apartment2-seed0 | drift-closed | 30 | 300 | 0.62 | 0.81 | 0.97 (ghosted 0.71) | 14.5"
        " | 185 → 300 | 12 (2) → 20 (9) | 1.25 | 10 |" in text
    )
    assert "1 scenes in 2.5 min (budget 30 min)" in text and "Skipped office0" in text
    # loop closure: F1 of the three methods, then ours immediate vs TSDF vs single field
    assert (
        "| synthetic:apartment?frames=31 | cpu | 0.93 | 0.61 | 0.9 | 0.92 (40 steps) | 0.7 | 0.4"
        " | 0.45 | 2 cm | 0.96 | 0.6 | 0.95 |" in text
    )
    assert "| synthetic:apartment?frames=31 | 1.25 | 4.5 | 321 | 3600 | 0.968 | 50 |" in text
    assert "| synthetic:apartment | 4 cm | – | 0.6 | 0.6 | 0.95 | 12.5 | – |" in text  # TSDF only
    # speed: training, ingest, graph update, memory per field and per m²
    assert "| cpu | cpu | 8 x 512 | 98304 | 250 | 393216 | 200 | 400 | yes | 2 |" in text
    assert "| cpu | 900 | 16 | 280 | 250 | 400 |" in text
    assert "| cpu | 60 | 1000000 | 1620 | 617284 | yes |" in text
    assert "| 10000 | 200 | 10000 | 27 | 13.5 | 54 |" in text
    assert "| cpu | 516.6 | 1033.3 | 1550.2 |" in text
    assert "| replica:office0 | 55 | 101.2 | 0.544 | 0.823 |" in text
    # query percentiles from the nested records; scale summary
    assert "| SDF 1000 points | continuous on cpu | 20 | 4 | 4 |" in text
    assert (
        "| synthetic:apartment?frames=200 | cpu | 200 x 1 | 5 | 3 | 40 | 1.01 | 1.01 | 1 | 1.2 |"
        in text
    )
    assert "| 10 → 150 | 1201 → 1240 |" in text
    # ablation: one row per variant, F1 against seconds drawn
    assert "| apartment2-seed0 | drift-closed | no prior | 0.05 | 0.3 | 10 | 10 |" in text
    # soak: RSS at the stop and after, checkpoints, log, the bar; the timeline drawn
    assert "| 60 | 8 x 1000 | 5 | 9000 | 15 / 61 | 60 | 0 | 0 | 0 | 20 | 300 | 20 |" in text
    assert "| 1000 → 1200 → 1250 | 1.042 | 1.083 | 2 | 6 / 3 | 25 / 10 | 4 | yes |" in text
    assert "storage.keyframe_ram_mb=32.0, storage.wal_compaction=True" in text
    for png in (
        "soak_rss",
        "f1_vs_time",
        "loop_f1",
        "graph_update",
        "query_latency",
        "scale",
        "ablation_f1_vs_s",
    ):
        assert f"](img/{png}.png)" in text
        size = (out.parent / "img" / f"{png}.png").stat().st_size
        assert 5_000 < size < 200_000, (png, size)


def test_query_histograms_count_every_request() -> None:
    rec = _query_record()
    for lat in [*rec["sdf"].values(), *rec["ingest_640x480"].values()]:
        hist = lat["histogram"]
        assert sum(hist["counts"]) == lat["n"] and len(hist["edges"]) == len(hist["counts"]) + 1
        assert hist["edges"][0] <= lat["p50_ms"] <= hist["edges"][-1]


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
    speed = {
        "profiles": {
            name: {
                "training": {"step_ms": ms, "points_per_s": pts, "compile_active": True},
                "sdf": {
                    "sizes": [
                        {"points": 1000, "points_per_s": 1e6},
                        {"points": 10**6, "points_per_s": sdf},
                    ]
                },
            }
            for name, ms, pts, sdf in (("cpu", 2.0, 1.2e7, 4e7), ("paper", 5.0, 2.5e7, 6e7))
        }
    }
    live = {"end_f1_5cm": 0.91, "settled_f1_5cm": 0.93, "frames": 300}
    (bin_dir / "ngm-bench").write_text(
        '#!/bin/bash\necho "device=$NGM_DEVICE $*" >&2\necho log line\n'
        f"if [[ $1 == speed ]]; then echo '{json.dumps(speed)}'; fi\n"
        f"if [[ $1 == live ]]; then echo '{json.dumps(live)}'; fi\n"
    )
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PYTHON": str(bin_dir / "python"), "NGM_GPU_CHECK_TESTS_S": "60"}
    out = _bash(str(GPU_CHECK), "--no-record", env=env)
    rec = json.loads(out.stdout)
    assert rec["skipped"] is False and rec["gpu_name"] == "Fake GPU" and rec["device"] == "cuda"
    paper = rec["cuda_paper_profile"]
    assert (paper["train_points_per_s"], paper["fps_at_5_iterations"]) == (2.5e7, 40.0)
    assert paper["sdf_points_per_s"] == 6e7 and rec["cpu_baseline"]["step_ms"] == 2.0
    assert rec["live_paper"]["end_f1_5cm"] == 0.91 and rec["f1_5cm"] == 0.91, out.stderr
    assert rec["bars_met"] is True and all(b["met"] for b in rec["bars"].values())
    runs = {k: v["stderr_tail"] for k, v in rec["runs"].items()}
    assert "device=cuda speed --profiles cpu,paper --device cuda" in runs["speed_cuda"]
    assert "device= speed --profiles cpu --device cpu" in runs["speed_cpu"]
    assert "device=cuda live --scene" in runs["live"] and rec["runs_ok"] is True
    assert out.returncode == 0 and rec["pytest_rc"] == 0 and rec["pytest"] == "3 passed in 0.1s"


def test_gpu_check_summary_flags_an_unmet_bar(tmp_path: Path) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from gpu_check_summary import summary
    finally:
        sys.path.pop(0)
    speed = {"profiles": {"paper": {"training": {"step_ms": 50.0, "points_per_s": 2e6}}}}
    (tmp_path / "speed_cuda.out").write_text("progress line\n" + json.dumps(speed))
    rec = summary(tmp_path)
    assert rec["bars"]["fps_at_5_iterations_paper"] == {"bar": 30.0, "value": 4.0, "met": False}
    assert rec["bars"]["sdf_points_per_s_paper"]["met"] is False and rec["bars_met"] is False
