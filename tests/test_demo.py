"""``ngm-service demo``: the quick plan end to end, and the shape of the full plan."""

from __future__ import annotations

import json

from ngm_service.cli import main
from ngm_service.demo import FULL, OUTPUT_FILES, drift_at_closure, timeline_for


def test_quick_demo_writes_meshes_view_and_report(tmp_path) -> None:
    out = tmp_path / "demo"
    out.mkdir()
    (out / "mesh_before_closure.ply").write_text("stale")  # from an older run
    assert main(["demo", "--quick", "--out", str(out), "--device", "cpu"]) == 0
    for name in OUTPUT_FILES:
        assert (out / name).is_file(), name
    assert (out / "mesh_before_closure.ply").read_bytes()[:3] == b"ply"
    report = json.loads((out / "report.json").read_text())
    for key in ("f1_before_closure", "f1_after_closure", "f1_gt_poses", "total_s"):
        assert key in report
    assert report["ratio_after_vs_gt"] == report["after_over_gt"]
    # measured: before the closure 0.26, after 0.46, GT-pose reference 0.45
    assert report["f1_after_closure"] > report["f1_before_closure"] + 0.1
    assert report["ratio_after_vs_gt"] >= 0.9 and report["f1_gt_poses"] > 0.3
    assert report["files"] == list(OUTPUT_FILES)
    assert report["slam_run"]["stats"]["graph_updates"] >= 1
    assert report["gt_pose_run"]["stats"]["graph_updates"] == 0
    assert (
        report["slam_run"]["status"]["iterations"] == report["gt_pose_run"]["status"]["iterations"]
    )  # the reference gets the same training budget
    assert report["drift"]["point_2m_error_m"] > 0.0


def test_full_plan_drifts_visibly_and_keeps_mapping_after_the_closure() -> None:
    _dataset, timeline = timeline_for(FULL)  # poses only: nothing is rendered here
    drift = drift_at_closure(timeline)
    assert drift["loop_keyframe"] == FULL.loop_frame
    assert 0.1 < drift["point_2m_error_m"] < 0.4  # visible before the closure, not absurd
    ids = timeline.keyframes.ids
    assert (ids > FULL.loop_frame).sum() >= 4  # keyframes at corrected poses repair the map
    assert len(timeline.graph_updates) == 1
