"""``ngm-bench live`` end to end on a tiny scene through a real service process, ``suite``'s
selection and summary, and the steps-per-field numbers of the map status."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from ngm_service.bench import suite
from ngm_service.bench.cli import main
from ngm_service.bench.live_scenario import prepare_scenario

TINY = """
map:
  encoding: {levels: 4, log2_table_size: 8, compile: "off"}
training: {fields_per_step: 2, rays_per_field: 32, learning_rate: 0.01}
queries: {mesh_block_cells: 8}
"""
SCENE = "synthetic:room?frames=40&width=160&height=120"
RATE = 30.0
METRICS = ("f1_5cm", "acc_ratio_5cm", "comp_ratio_5cm", "acc_cm", "comp_cm")
NUMBERS = (
    "rate",
    "stream_s",
    "gt_area_m2",
    "map_mib_per_m2",
    "field_bank_mb",
    "ack_ms_p50",
    "ack_ms_p99",
    *(f"{p}{k}" for p in ("end_", "settled_") for k in (*METRICS, "mesh_s")),
    *(f"{p}field_steps_median" for p in ("end_", "settled_")),
)
INTS = (
    "frames",
    "keyframes",
    "fields",
    *(f"{p}{k}" for p in ("end_", "settled_") for k in ("iterations", "vertices")),
    *(f"{p}field_steps_min" for p in ("end_", "settled_")),
)


@pytest.fixture(scope="module")
def live_record(tmp_path_factory):
    """One tiny ``ngm-bench live --poses drift-closed`` run (its printed record)."""
    tmp = tmp_path_factory.mktemp("live")
    cfg = tmp / "tiny.yaml"
    cfg.write_text(TINY)
    argv = ["live", "--scene", SCENE, "--poses", "drift-closed", "--rate", str(RATE)]
    argv += ["--settle-s", "1", "--config", str(cfg), "--samples", "20000"]
    argv += ["--keyframe-trans", "0", "--keyframe-rot", "0"]  # every 8th frame: 5 keyframes
    argv += ["--json", "--quiet", "--no-record", "--results-dir", str(tmp / "results")]
    out = io.StringIO()  # capsys is function-scoped; the run is shared by the module
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setenv("NGM_CACHE_DIR", str(tmp / "cache"))  # renders and GT mesh: not the user's
        assert main(argv) == 0
    assert not (tmp / "results").exists()  # --no-record
    return json.loads(out.getvalue().strip())


def test_live_record_has_every_key_with_sane_values(live_record):
    r = live_record
    assert r["scene"] == SCENE and r["poses"] == "drift-closed" and r["profile"] == "cpu"
    assert r["frames"] == 40 and r["keyframes"] == 5 and r["graph_updates"] == 1
    for key in NUMBERS:
        assert isinstance(r[key], int | float) and math.isfinite(r[key]), key
    for key in INTS:
        assert isinstance(r[key], int) and r[key] >= 0, key
    for p in ("end_", "settled_"):
        assert 0.0 <= r[f"{p}f1_5cm"] <= 1.0
        assert r[f"{p}mesh_s"] > 0 and r[f"{p}vertices"] > 0
        assert r[f"{p}field_steps_min"] <= r[f"{p}field_steps_median"]
        assert r[f"{p}field_steps_median"] <= max(r[f"{p}iterations"], 0)
    assert r["settled_iterations"] >= r["end_iterations"]
    for p in ("end_", "settled_", "region_"):  # where each mesh request's time went
        parts = r[f"{p}mesh_timings"]
        assert {"queue_s", "evaluate_s", "march_s", "weld_s", "transfer_s"} <= set(parts)
        assert sum(parts.values()) == pytest.approx(r[f"{p}mesh_s"], rel=0.05, abs=0.02)
    # one keyframe more: the changed region only, part of the map
    assert r["region_blocks"] is not None and 0 < r["region_faces"] <= 2 * r["settled_vertices"]
    assert r["map_mib_per_m2"] == pytest.approx(r["field_bank_mb"] / r["gt_area_m2"])
    assert r["stream_s"] == pytest.approx(r["frames"] / RATE, rel=0.25, abs=0.3)


def test_live_record_has_the_tsdf_baseline(live_record):
    t = live_record["tsdf"]
    assert t["voxel_m"] == 0.02 and t["keyframes"] == live_record["keyframes"]
    for key in (*METRICS, "integrate_ms_per_keyframe", "extract_s", "reintegrate_s"):
        assert isinstance(t[key], int | float) and math.isfinite(t[key]), key
    assert 0.0 <= t["f1_5cm_ghosted"] <= 1.0 and 0.0 < t["f1_5cm"] <= 1.0


@pytest.mark.parametrize("poses", ["gt", "drift-closed"])
def test_scenario_poses_are_in_memory_before_the_stream(poses):
    sc = prepare_scenario("synthetic:room?frames=40&width=32&height=24", poses, 10, seed=0)
    gt = sc.dataset.poses_W_C
    assert [e.keyframe_id for e in sc.keyframes][:4] == [0, 10, 20, 30]
    assert all(e.frame is not None and e.frame.depth_m.shape == (24, 32) for e in sc.keyframes)
    sent = np.array([e.frame.T_W_C for e in sc.keyframes])
    ids = [e.keyframe_id for e in sc.keyframes]
    if poses == "gt":  # zero drift, no loop closure: the service gets the GT poses
        assert sc.final_poses is None and len(sc.keyframes) == 4
        np.testing.assert_allclose(sent, gt[ids], atol=1e-9)
    else:  # drifted as sent, corrected to the GT by the closure at the last frame
        assert ids[-1] == 39 and set(sc.final_poses) == set(ids)
        assert np.abs(sent[1:] - gt[ids][1:]).max() > 1e-4
        np.testing.assert_allclose([sc.final_poses[i] for i in ids], gt[ids], atol=1e-9)


def test_suite_lists_the_fixed_scenes_and_selects_by_index_or_name():
    names = [s.name for s in suite.SUITE]
    assert len(names) == 14 and len(set(names)) == 14 and names[0] == "office0"
    assert all("width=640&height=360" in s.spec for s in suite.SUITE)
    drift = [s for s in suite.SUITE if s.poses == "drift-closed"]
    assert len(drift) == 12 and all("apartment" in s.spec for s in drift)
    assert {s.seed for s in drift} == {0, 1} and sum("noise=1" in s.spec for s in drift) == 6
    picked = suite.select_scenes("room,0")
    assert [s.name for s in picked] == ["office0", "room"]
    with pytest.raises(ValueError, match="no scene"):
        suite.select_scenes("nowhere")


def test_suite_summary_names_the_worst_scene(live_record, tmp_path):
    scenes = [
        suite.SuiteScene("tiny-a", SCENE, "gt"),
        suite.SuiteScene("tiny-b", SCENE, "drift-closed", seed=1),
        suite.SuiteScene("absent", SCENE, "gt", needs=tmp_path / "no-such-data"),
    ]
    seen, emitted = [], []

    def fake_live(args):  # the real run is the module's record; this checks the bookkeeping
        seen.append((args.scene, args.poses, args.seed, args.settle_s))
        rec = dict(live_record, tsdf=dict(live_record["tsdf"]))
        if args.poses == "gt":
            rec["end_f1_5cm"] = rec["settled_f1_5cm"] = 0.25
            rec["tsdf"]["f1_5cm"] = 0.5
        return rec

    summary = suite.run_suite(
        scenes, {"settle_s": 1.0}, emitted.append, runner=fake_live, record=False
    )
    assert seen == [(SCENE, "gt", 0, 1.0), (SCENE, "drift-closed", 1, 1.0)]
    assert [r["suite_scene"] for r in emitted] == ["tiny-a", "tiny-b"]
    assert summary["scenes"] == 2 and summary["failed"] == []
    assert summary["min_f1_5cm"] == 0.25 and summary["min_f1_5cm_scene"] == "tiny-a"
    assert summary["min_f1_5cm_settled"] == min(0.25, live_record["settled_f1_5cm"])
    assert summary["min_tsdf_f1_5cm"] == min(0.5, live_record["tsdf"]["f1_5cm"])
    assert summary["skipped"] == [{"scene": "absent", "reason": f"data absent: {scenes[2].needs}"}]
    assert summary["within_budget"] is True and summary["wall_s"] >= 0


def test_suite_goes_on_after_a_failed_scene(live_record):
    def flaky(args):
        if args.seed == 0:
            raise RuntimeError("service died")
        return dict(live_record)

    scenes = [suite.SuiteScene("bad", SCENE, "gt"), suite.SuiteScene("good", SCENE, "gt", 1)]
    with contextlib.redirect_stderr(io.StringIO()):
        summary = suite.run_suite(scenes, {}, lambda r: None, runner=flaky, record=False)
    assert summary["scenes"] == 1 and summary["min_f1_5cm_scene"] == "good"
    assert summary["failed"] == [{"scene": "bad", "error": "RuntimeError: service died"}]


def test_map_status_reports_steps_per_field(frames, tmp_path: Path):
    import torch

    from ngm_service.bench.quality import dataset_keyframe
    from ngm_service.engine.mapper import Mapper
    from ngm_service.transport.convert import status_to_wire
    from tests.conftest import tiny_settings

    mapper = Mapper.from_settings(tiny_settings("tcp/127.0.0.1:1"), torch.device("cpu"))
    assert mapper.status().field_steps_min == 0 and mapper.status().field_steps_median == 0.0
    mapper.add_keyframe(dataset_keyframe(frames[0], 0, frames[0].T_W_C))
    for _ in range(3):
        mapper.train_step()
    st = mapper.status()
    steps = mapper.bank.iterations[mapper.bank.alive_ids()].numpy()
    assert st.fields == len(steps) > 0 and steps.max() > 0
    assert st.field_steps_min == int(steps.min())
    assert st.field_steps_median == pytest.approx(float(np.median(steps)))
    wire = status_to_wire(
        _engine_status(st),
        map_id="default",
        service_version="t",
        profile="cpu",
        ready=True,
        points_per_s=0.0,
    )
    assert wire.field_steps_min == st.field_steps_min
    assert wire.field_steps_median == st.field_steps_median


def _engine_status(map_status):
    from ngm_service.engine.commands import EngineStatus, QueueDepths

    return EngineStatus(
        map=map_status,
        device="cpu",
        mode="continuous",
        queues=QueueDepths(0, 0, 0),
        iterations_per_s=0.0,
        uptime_s=1.0,
        training=False,
    )
