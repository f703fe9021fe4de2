"""``ngm-bench slam`` end to end on a small scene: a real service process, the front-end,
the scoring, and the record (its keys and that it is appended to the results file)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("open3d")
pytest.importorskip("cv2")

from ngm_service.bench.cli import main
from ngm_service.datasets import open_dataset

pytestmark = pytest.mark.slow

SCENE = "synthetic:room?frames=60&laps=1.5&width=320&height=240"


def test_bench_slam_scores_a_run_and_records_it(tmp_path: Path, capsys) -> None:
    rc = main(["slam", "--scene", SCENE, "--settle-s", "2", "--no-gt-run", "--samples", "20000",
               "--results-dir", str(tmp_path), "--json", "--quiet"])  # fmt: skip
    assert rc == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    keys = (
        "ate_rmse_cm",
        "ate_rmse_cm_before_closure",
        "ate_pct_path",
        "frames_tracked",
        "frames_skipped",
        "frames_lost",
        "frontend_fps",
        "frontend_fps_alone",
        "f1_5cm",
    )
    for key in keys:
        assert rec[key] is not None, key
    assert rec["frames_tracked"] + rec["frames_lost"] == rec["frames"] == len(open_dataset(SCENE))
    assert rec["loop_closures_accepted"] >= 1  # the second lap sees the start again
    assert rec["ate_rmse_cm"] < 2.0 and rec["frontend_fps_alone"] > 0
    assert rec["f1_5cm"] > 0.5  # a real mesh of the room, in the aligned frame
    stored = json.loads(Path(rec["results_file"]).read_text())
    assert stored[-1]["ate_rmse_cm"] == pytest.approx(rec["ate_rmse_cm"])
