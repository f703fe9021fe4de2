"""``ngm-bench speed`` and ``ngm-bench scale`` end to end at tiny sizes (seconds)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ngm_service.bench.baselines.results import append_result, load_results
from ngm_service.bench.cli import main
from ngm_service.bench.scale import scene_with_frames, summarise

TINY = """
map:
  encoding: {levels: 4, log2_table_size: 8, compile: "off"}
training: {fields_per_step: 2, rays_per_field: 32, learning_rate: 0.01}
"""
ROOM = "synthetic:room?frames=8&width=40&height=30"


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    return cfg


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip())


def test_speed_record_structure_and_results_file(tmp_path, tiny, capsys):
    results = tmp_path / "results"
    append_result(
        "quality", {"scene": ROOM, "profile": "cpu", "poses": "gt", "fields": 12}, results
    )
    argv = ["speed", "--profiles", "cpu", "--config", str(tiny), "--steps", "2", "--warmup", "1"]
    argv += ["--ingest-keyframes", "2", "--fields", "10,3000", "--graph-keyframes", "20"]
    argv += ["--updates", "5", "--sdf-fields", "4", "--sdf-sizes", "10,2000"]
    argv += ["--json", "--results-dir", str(results)]
    rec = _run(argv, capsys)
    assert rec["bench"] == "speed" and rec["device"] == "cpu"
    cpu = rec["profiles"]["cpu"]
    train = cpu["training"]
    assert train["points"] == 2 * 32 * 24 and train["step_ms"] > 0
    assert train["points_per_s"] == pytest.approx(train["points"] / train["step_ms"] * 1e3)
    sdf = cpu["sdf"]
    assert sdf["fields"] == 4 and [r["points"] for r in sdf["sizes"]] == [10, 2000]
    for row in sdf["sizes"]:
        assert row["points_per_s"] == pytest.approx(row["points"] / row["median_ms"] * 1e3)
        assert 0.0 < row["observed_fraction"] < 1.0  # 4 fields of r = 1 m in a 6 x 5 x 2.5 m box
    ingest = cpu["ingest_640x480"]
    assert ingest["keyframes"] == 2 and ingest["first_fields_added"] > 0
    assert ingest["fields"] >= ingest["first_fields_added"] and ingest["median_ms"] > 0
    assert ingest["median_cpu_ms"] > 0
    mem = cpu["memory_per_field"]
    # float32 table 4 levels x 2 features x 2^8 = 8 KiB; MLP 8 -> 32 -> 4: 420 floats
    assert mem["params_kib"] == pytest.approx(8 + (32 * 8 + 32 + 4 * 32 + 4) * 4 / 1024)
    assert mem["moments_kib"] == pytest.approx(2 * mem["params_kib"])
    assert mem["slot_kib"] > mem["params_kib"] + mem["moments_kib"]
    small, big = rec["graph_update"]
    assert (small["fields"], small["moved"], big["fields"], big["moved"]) == (10, 10, 3000, 3000)
    assert small["keyframes"] == big["keyframes"] == 20 and small["updates"] == 5
    # 300x the fields moved costs more, and sanely less than 300x the time (one batched op)
    assert big["min_ms"] > small["min_ms"]
    assert big["median_ms"] < 300 * small["median_ms"] + 50
    (surf,) = rec["surface"]
    assert surf["scene"] == ROOM and surf["fields"] == 12 and 20 < surf["gt_area_m2"] < 500
    assert surf["fields_per_m2"] == pytest.approx(12 / surf["gt_area_m2"])
    assert surf["mb_per_m2"]["cpu"] == pytest.approx(surf["fields_per_m2"] * mem["slot_mb"])
    stored = load_results(results)["speed"]
    assert len(stored) == 1 and stored[0]["graph_update"] == rec["graph_update"]
    assert stored[0]["command"] and stored[0]["machine"]["cpu_count"] >= 1


def test_speed_rejects_bad_field_counts():
    with pytest.raises(SystemExit, match="--fields"):
        main(["speed", "--fields", "10,x", "--no-record"])


def test_scale_series_summary_and_results_file(tmp_path, tiny, capsys):
    results = tmp_path / "results"
    argv = ["scale", "--scene", "synthetic:apartment?width=40&height=30", "--frames", "40"]
    argv += ["--keyframe-every", "5", "--iterations-per-keyframe", "1", "--config", str(tiny)]
    argv += ["--json", "--quiet", "--results-dir", str(results)]
    rec = _run(argv, capsys)
    assert rec["scene"] == "synthetic:apartment?width=40&height=30&frames=40"
    assert rec["keyframes"] == 8 and rec["frames_per_lap"] == 40 and not rec["truncated"]
    series = rec["series"]
    assert [p["keyframe"] for p in series] == list(range(1, 8))  # keyframe 0 is the warm-up
    assert [p["frame"] for p in series] == list(range(5, 40, 5))
    for p in series:
        assert p["frame_s"] == pytest.approx(p["ingest_s"] + p["train_s"])
        assert p["rss_mb"] > 50 and p["bank_mb"] > 0 and p["store_mb"] > 0
    assert [p["fields"] for p in series] == sorted(p["fields"] for p in series)
    s = rec["summary"]
    assert s["keyframes_timed"] == 7 and s["fields_last"] == series[-1]["fields"]
    assert s["last_vs_first_ratio"] == pytest.approx(
        s["last_quarter_median_s"] / s["first_quarter_median_s"]
    )
    assert s["ms_per_frame"] == pytest.approx(1e3 * s["median_keyframe_s"] / 5)
    assert len(load_results(results)["scale"][0]["series"]) == 7


def test_scale_laps_continue_keyframe_ids_and_deadline_truncates(tmp_path, tiny, capsys):
    argv = ["scale", "--scene", ROOM, "--frames", "8", "--laps", "2", "--keyframe-every", "4"]
    argv += ["--iterations-per-keyframe", "0", "--config", str(tiny), "--json", "--quiet"]
    rec = _run([*argv, "--no-record"], capsys)
    assert [p["frame"] for p in rec["series"]] == [4, 8, 12]  # lap 2 continues the ids
    rec = _run([*argv, "--no-record", "--max-minutes", "0"], capsys)
    assert rec["truncated"] and rec["series"] == [] and rec["keyframes"] == 0


def test_scene_frames_and_quarter_summary():
    assert scene_with_frames("synthetic:room?frames=3&width=8", 50) == (
        "synthetic:room?frames=50&width=8"
    )
    assert scene_with_frames("replica:/data/office0", 50) == "replica:/data/office0"
    series = [
        {"frame_s": t, "rss_mb": 1, "bank_mb": 2, "store_mb": 3, "fields": 4} for t in range(1, 9)
    ]
    s = summarise(series, keyframe_every=2)
    assert (s["first_quarter_median_s"], s["last_quarter_median_s"]) == (1.5, 7.5)
    assert s["last_vs_first_ratio"] == 5.0 and s["ms_per_frame"] == 2250.0
    assert summarise(series[:3], 1)["last_vs_first_ratio"] is None
