"""``ngm-bench quality`` end to end on a tiny synthetic scene (seconds, not minutes)."""

from __future__ import annotations

import json

import pytest

from ngm_service.bench.cli import main

TINY = """
map:
  encoding: {levels: 4, log2_table_size: 8, compile: "off"}
training: {fields_per_step: 2, rays_per_field: 32, learning_rate: 0.01}
queries: {mesh_block_cells: 8}
"""
KEYS = (
    "scene",
    "profile",
    "device",
    "frames",
    "keyframes",
    "fields",
    "iterations",
    "train_s",
    "wall_s",
    "points_per_s",
    "model_mb",
    "f1_5cm",
    "acc_ratio_5cm",
    "comp_ratio_5cm",
    "acc_cm",
    "comp_cm",
    "mesh_s",
)


@pytest.mark.parametrize("poses", ["gt", "drift-closed"])
def test_quality_prints_one_json_record_and_appends_it(tmp_path, capsys, poses):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    results = tmp_path / "results"
    argv = [
        "quality",
        "--scene",
        "synthetic:room?frames=8&width=40&height=30",
        "--profile",
        "cpu",
        "--config",
        str(cfg),
        "--poses",
        poses,
        "--keyframe-every",
        "3",
        "--iterations-per-keyframe",
        "2",
        "--voxel-size",
        "0.06",
        "--samples",
        "2000",
        "--json",
        "--quiet",
        "--results-dir",
        str(results),
        "--out",
        str(tmp_path / "out"),
    ]
    assert main(argv) == 0
    record = json.loads(capsys.readouterr().out.strip())
    for key in KEYS:
        assert key in record, key
    assert record["poses"] == poses and record["keyframes"] >= 2
    assert record["iterations"] == 2 * record["keyframes"]
    # 8 frames of 40x30 with the prior (2 steps per keyframe): measured 0.48 at both poses
    assert 0.3 < record["f1_5cm"] <= 1.0
    files = list(results.glob("*-quality.json"))
    assert len(files) == 1
    stored = json.loads(files[0].read_text())
    assert isinstance(stored, list) and stored[-1]["scene"] == record["scene"]
    assert (tmp_path / "out" / "mesh.ply").stat().st_size > 0
    if poses == "drift-closed":
        assert "graph_update_ms" in record


def test_query_measures_a_running_service(make_service, zrouter, capsys, tmp_path, monkeypatch):
    make_service()
    monkeypatch.chdir(tmp_path)  # the record goes to ./benchmarks/results of this run
    code = main(
        ["query", "--connect", zrouter, "--keyframes", "3", "--sizes", "1,10", "--repeats", "3"]
    )
    assert code == 0
    record = json.loads(capsys.readouterr().out)
    assert record["ingest_640x480"]["back_to_back"]["acked"] == 3
    assert set(record["sdf"]) == {"1", "10"}
    assert record["sdf"]["10"]["timeouts"] == 0
    assert list((tmp_path / "benchmarks" / "results").glob("*-query.json"))
