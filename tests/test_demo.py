"""``ngm-service demo --quick`` runs end to end and writes its files."""

from __future__ import annotations

import json

from ngm_service.cli import main


def test_quick_demo_writes_meshes_view_and_report(tmp_path) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "--device", "cpu"]) == 0
    for name in (
        "mesh_before_closure.ply",
        "mesh_after_closure.ply",
        "render_view.png",
        "report.json",
    ):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    for key in ("f1_before_closure", "f1_after_closure", "f1_gt_poses", "total_s"):
        assert key in report
    assert report["slam_run"]["stats"]["graph_updates"] >= 1
