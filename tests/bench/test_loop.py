"""``ngm-bench loop`` end to end on a tiny looping scene, and the single-field ablation's parts."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest
import torch

from ngm_service.bench import single_field as sf
from ngm_service.bench.cli import main
from ngm_service.config import load_settings
from ngm_service.core.types import GraphUpdate, Keyframe
from ngm_service.datasets import open_dataset

TINY = """
map:
  encoding: {levels: 4, log2_table_size: 8, compile: "off"}
training: {fields_per_step: 2, rays_per_field: 32, learning_rate: 0.01}
queries: {mesh_block_cells: 8}
"""
SCENE = "synthetic:room?frames=24&width=32&height=24"


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory):
    """One tiny ``ngm-bench loop`` run: (stdout record, results folder)."""
    tmp = tmp_path_factory.mktemp("loop")
    cfg = tmp / "tiny.yaml"
    cfg.write_text(TINY)
    results = tmp / "results"
    argv = ["loop", "--scene", SCENE, "--profile", "cpu", "--config", str(cfg)]
    argv += ["--keyframe-every", "4", "--iterations-per-keyframe", "2", "--steps-after", "3"]
    argv += ["--recover-cap-s", "0.5", "--voxel-size", "0.2", "--tsdf-voxel", "0.1"]
    argv += ["--samples", "1000", "--timeline-points", "1", "--device", "cpu"]
    argv += ["--json", "--quiet", "--results-dir", str(results)]
    out = io.StringIO()  # capsys is function-scoped; the run is shared by the module
    with contextlib.redirect_stdout(out):
        assert main(argv) == 0
    return json.loads(out.getvalue().strip()), results


def test_record_has_the_report_keys(loop_run):
    record, _ = loop_run
    for key in ("bench", "scene", "profile", "device", "frames", "keyframes", "fields"):
        assert key in record, key
    assert record["bench"] == "loop" and record["scene"] == SCENE
    ours_keys = ("f1_gt", "f1_drifted", "f1_after_update", "f1_after_steps", "f1_gt_after_steps")
    for key in (*ours_keys, "steps_after", "ratio_after_update_vs_gt", "train_s"):
        assert key in record["ours"], key
    for key in ("voxel_m", "f1_ghosted", "f1_reintegrated", "reintegrate_s"):
        assert key in record["tsdf"], key
    for key in ("f1_gt", "f1_after_update", "f1_equal_time", "recover_s", "curve"):
        assert key in record["single_field"], key
    for row in record["timeline"]:
        assert {"keyframe", "ours", "single_field", "tsdf"} <= set(row)
    phases = [row["phase"] for row in record["timeline"]]
    assert phases[-2:] == ["after_update", "after_steps"] and "drifted" in phases
    for value in (record["ours"]["f1_gt"], record["tsdf"]["f1_ghosted"]):
        assert 0.0 <= value <= 1.0


def test_update_moves_our_fields_and_is_timed(loop_run):
    record, _ = loop_run
    ours = record["ours"]
    assert 0 < ours["fields_moved"] <= record["fields"]
    assert 0.0 < record["update_apply_ms"] < 1e4
    assert record["ours"]["steps_after"] == 3 and ours["after_steps_s"] > 0
    ratio = record["tsdf"]["reintegrate_s"] / (record["update_apply_ms"] / 1e3)
    assert math.isclose(record["time_to_consistent_ratio"], ratio, rel_tol=1e-9)
    # 32x24 images, 0.2 m mesh voxel, 12 steps before the update: measured over seeds 0-8,
    # GT 0.116-0.155, drifted 0.057-0.099, after the update 0.117-0.153 (after / drifted
    # 1.37-2.6, median 1.67; after / GT 0.79-1.05, median 1.0, and 0.83-1.10 with the
    # sampler before the fixed-shape draw): ratios of noisy F1s, so the bars leave room
    assert ours["f1_gt"] > 0.08 and ours["f1_after_update"] > 1.3 * ours["f1_drifted"]
    assert ours["ratio_after_update_vs_gt"] >= 0.75
    assert math.isclose(ours["ratio_after_update_vs_gt"], ours["f1_after_update"] / ours["f1_gt"])


def test_single_field_is_one_unmoved_trained_field(loop_run):
    record, _ = loop_run
    s = record["single_field"]
    assert s["fields"] == 1
    assert s["fields_moved"] == 0  # anchored to keyframe 0, which the correction keeps
    assert s["iterations"] > 0 and s["field_steps"] == s["iterations"]  # every step trains it
    assert s["encoding"]["kind"] == "hashgrid" and s["encoding"]["log2_table_size"] == 16
    times = [t for t, _ in s["curve"]]
    assert s["curve"][0] == [0.0, s["f1_after_update"]]
    assert times == sorted(times) and s["curve_steps"] == sorted(s["curve_steps"])


def test_single_field_gets_at_least_our_training_time(loop_run):
    record, _ = loop_run
    s, ours = record["single_field"], record["ours"]
    assert s["budget"] == "time"
    # Each keyframe trains until it has spent our seconds for that keyframe (at least one step).
    assert s["train_s"] >= ours["train_s"] and s["gt_train_s"] >= ours["gt_train_s"]
    assert s["steps_before_update"] >= len(record["timeline"]) and s["gt_steps"] >= 1


def test_tsdf_is_timed_best_of_its_repeats(loop_run):
    tsdf = loop_run[0]["tsdf"]
    assert len(tsdf["reintegrate_runs_s"]) == 3
    assert tsdf["reintegrate_s"] == min(tsdf["reintegrate_runs_s"]) > 0


def test_results_file_holds_the_record(loop_run):
    record, results = loop_run
    files = list(results.glob("*-loop.json"))
    assert len(files) == 1 and record["results_file"] == str(files[0])
    stored = json.loads(files[0].read_text())
    assert isinstance(stored, list) and len(stored) == 1
    last = stored[-1]
    assert last["kind"] == "loop" and "command" in last and "machine" in last
    assert json.loads(json.dumps(last)) == last
    for key in ("ours", "tsdf", "single_field", "timeline", "update_apply_ms"):
        assert last[key] == record[key], key


def test_scene_sphere_covers_the_box_plus_margin():
    s = sf.scene_sphere(np.array([[0.0, 0.0, 0.0], [4.0, 3.0, 0.0]]), margin_m=0.5)
    assert s.center_W == (2.0, 1.5, 0.0) and s.radius_m == pytest.approx(3.0)
    with pytest.raises(ValueError, match="bounds_W"):
        sf.scene_sphere(np.array([[1.0, 0, 0], [0.0, 1, 1]]))


def test_single_field_settings_scale_the_hash_grid():
    base = load_settings("cpu", device="cpu")
    s = sf.single_field_settings(base, sf.SceneSphere((0.0, 0.0, 0.0), 6.0))
    enc = s.map.encoding
    assert enc.kind == "hashgrid" and enc.log2_table_size == 16
    assert enc.hash_max_resolution == 2048 * 6  # finest cell 2 R / res = 2 r / 2048
    assert s.map.field_radius_m == 6.0 and s.map.parent_rule == "creator"
    train = s.training
    assert train.fields_per_step == 1
    assert train.rays_per_field == base.training.fields_per_step * base.training.rays_per_field


def test_single_field_permutohedral_keeps_the_finest_cell_in_metres():
    base = load_settings("cpu", device="cpu")
    s = sf.single_field_settings(base, sf.SceneSphere((0.0, 0.0, 0.0), 4.0), "permutohedral")
    enc = s.map.encoding
    assert enc.kind == "permutohedral" and enc.log2_table_size == 16
    # scale is in units of the field cube: 2 R * finest = 2 r * base finest
    assert 2 * 4.0 * enc.finest_scale == pytest.approx(2 * 1.0 * base.map.encoding.finest_scale)
    with pytest.raises(ValueError, match="encoding"):
        sf.single_field_settings(base, sf.SceneSphere((0.0, 0.0, 0.0), 4.0), "voxels")


def _kf(frame, kid, T_W_C):
    return Keyframe(kid, 0.0, frame.rgb, frame.depth_m, frame.intrinsics, T_W_C)


def test_the_single_field_follows_its_first_keyframe_and_trains():
    ds = open_dataset("synthetic:room?frames=8&width=32&height=24")
    base = load_settings("cpu", device="cpu", map={"encoding": {"levels": 4, "compile": "off"}})
    sphere = sf.dataset_sphere(ds)
    mapper = sf.single_field_mapper(sf.single_field_settings(base, sphere), "cpu")
    f0, f4 = ds[0], ds[4]
    (fid,) = sf.seed_single_field(mapper, 0, f0.T_W_C, sphere).tolist()
    mapper.add_keyframe(_kf(f0, 0, f0.T_W_C))
    mapper.add_keyframe(_kf(f4, 4, f4.T_W_C))
    sf.check_single_field(mapper, 4)
    losses = [mapper.train_step().losses["total"] for _ in range(3)]
    assert all(math.isfinite(v) for v in losses)
    assert int(mapper.bank.iterations[fid]) == 3
    T = f0.T_W_C.copy()
    T[:3, 3] += (0.3, -0.2, 0.1)
    res = mapper.apply_graph_update(GraphUpdate(1, {0: T, 4: f4.T_W_C}))
    assert res.fields_moved == (fid,)
    moved = mapper.bank.centers_W()[fid].double()
    expected = torch.tensor(sphere.center_W, dtype=torch.float64) + torch.tensor([0.3, -0.2, 0.1])
    assert torch.allclose(moved, expected, atol=1e-4)


def test_a_too_small_sphere_is_an_error_not_a_second_field():
    ds = open_dataset("synthetic:room?frames=8&width=32&height=24")
    base = load_settings("cpu", device="cpu", map={"encoding": {"levels": 4, "compile": "off"}})
    small = sf.SceneSphere(tuple(float(c) for c in ds[0].T_W_C[:3, 3]), 0.5)
    mapper = sf.single_field_mapper(sf.single_field_settings(base, small), "cpu")
    sf.seed_single_field(mapper, 0, ds[0].T_W_C, small)
    mapper.add_keyframe(_kf(ds[0], 0, ds[0].T_W_C))
    with pytest.raises(RuntimeError, match="beyond the sphere"):
        sf.check_single_field(mapper, 0)


def test_recovery_curve_stops_at_the_target():
    f1 = iter([0.5, 0.7, 0.95])
    rec = sf.recovery_curve(lambda: 0.25, lambda: next(f1), 0.2, target=0.9, first_s=1.0, cap_s=10)
    assert rec["curve"] == [[0.0, 0.2], [1.0, 0.5], [2.0, 0.7], [4.0, 0.95]]
    assert rec["curve_steps"] == [0, 4, 8, 16]
    assert rec["f1_equal_time"] == 0.5 and rec["recover_s"] == 4.0 and rec["recovered"]
    capped = sf.recovery_curve(lambda: 1.0, lambda: 0.1, 0.0, target=0.9, first_s=1, cap_s=3)
    assert capped["recover_s"] is None and not capped["recovered"]
    assert [t for t, _ in capped["curve"]] == [0.0, 1.0, 2.0]
