"""TSDF baseline on an analytic box room: fusion, timings, loop-closure ghosting, re-integration."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("trimesh")

from ngm_service.bench.baselines import results, tsdf
from ngm_service.datasets.types import Frame, Intrinsics

try:
    tsdf.open3d_module()  # (sets OMP_WAIT_POLICY=PASSIVE first, as the benchmarks do)
except ImportError:
    pytest.skip("open3d is not installed (pip install open3d-cpu==0.19.0)", allow_module_level=True)

HALF = np.array([2.0, 1.5, 1.25])  # the room is the box [-HALF, HALF], metres
K = Intrinsics(fx=80.0, fy=80.0, cx=59.5, cy=44.5, width=120, height=90)


def _look(yaw: float, position: np.ndarray) -> np.ndarray:
    """Camera-to-world pose looking horizontally along ``yaw`` (OpenCV axes, world z up)."""
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(down, fwd), down, fwd], axis=1)
    T[:3, 3] = position
    return T


def _render(T_W_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth and a wall-coded colour of the box room from ``T_W_C``."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    d_C = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1)
    d_W = d_C @ T_W_C[:3, :3].T
    o = T_W_C[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d_W > 0, (HALF - o) / d_W, (-HALF - o) / d_W)
    t = np.where(np.abs(d_W) < 1e-12, np.inf, t)
    depth = t.min(-1).astype(np.float32)  # d_C has unit z, so the ray parameter is z-depth
    axis = t.argmin(-1)
    rgb = np.zeros((*depth.shape, 3), np.uint8)
    rgb[np.arange(3)[None, None, :] == axis[..., None]] = 200
    return rgb, depth


def _frames(n: int = 12) -> list[Frame]:
    out = []
    for i in range(n):
        T = _look(2 * np.pi * i / n, np.array([0.3 * np.cos(i), 0.2 * np.sin(i), 0.1]))
        rgb, depth = _render(T)
        out.append(Frame(i, 0.1 * i, rgb, depth, K, T))
    return out


def _wall_error(vertices: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest wall of the box (inside points)."""
    return np.min(HALF - np.abs(vertices), axis=1)


def _drift(T: np.ndarray, i: int) -> np.ndarray:
    """A pose moved by a drift that grows with ``i`` (translation and yaw)."""
    c, s = np.cos(0.02 * i), np.sin(0.02 * i)
    D = np.eye(4)
    D[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    D[:3, 3] = [0.03 * i, 0.0, 0.0]
    return D @ T


def test_fuse_reconstructs_the_walls_with_colour_and_timings() -> None:
    res = tsdf.fuse(_frames(), tsdf.TsdfConfig(voxel_m=0.05))
    mesh = res.mesh
    assert len(mesh.faces) > 1000
    err = _wall_error(np.asarray(mesh.vertices))
    assert np.percentile(np.abs(err), 95) < 0.05
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    assert mesh.visual.vertex_colors[:, :3].max() > 100
    t = res.timings()
    assert t["n_frames"] == 12 and t["voxel_m"] == 0.05 and t["sdf_trunc_m"] == pytest.approx(0.2)
    assert t["integrate_ms_per_frame"] > 0 and t["extract_s"] > 0
    assert res.total_s == pytest.approx(res.integrate_s + res.extract_s)
    json.dumps(t)


def test_tuples_and_frames_give_the_same_mesh_and_no_colour_works() -> None:
    frames = _frames(6)
    cfg = tsdf.TsdfConfig(voxel_m=0.08, colour=False)
    a = tsdf.fuse(frames, cfg).mesh
    b = tsdf.fuse(((f.rgb, f.depth_m, f.intrinsics, f.T_W_C) for f in frames), cfg).mesh
    np.testing.assert_allclose(a.vertices, b.vertices)
    assert len(a.faces) > 0


def test_depth_trunc_drops_far_surfaces() -> None:
    frames = _frames(6)

    def n_faces(depth_trunc_m: float) -> int:
        cfg = tsdf.TsdfConfig(voxel_m=0.08, depth_trunc_m=depth_trunc_m)
        return len(tsdf.fuse(frames, cfg).mesh.faces)

    assert n_faces(1.0) == 0  # every wall is farther than 1 m from every camera
    assert 0 < n_faces(1.8) < n_faces(5.0)


def test_loop_closure_ghosting_then_reintegration() -> None:
    frames = _frames()
    cfg = tsdf.TsdfConfig(voxel_m=0.05)
    loop = tsdf.LoopClosureTsdf(cfg)
    for i, f in enumerate(frames):
        loop.add_keyframe(
            100 + i, Frame(f.index, f.timestamp_s, f.rgb, f.depth_m, K, _drift(f.T_W_C, i))
        )
    assert len(loop) == len(frames)
    ghosted = loop.mesh()
    loop.update_poses({100 + i: f.T_W_C for i, f in enumerate(frames)})
    still_ghosted = loop.mesh()  # a graph update does not touch the fused volume
    np.testing.assert_allclose(still_ghosted.mesh.vertices, ghosted.mesh.vertices)
    fixed = loop.reintegrate()
    err_ghost = np.abs(_wall_error(np.asarray(ghosted.mesh.vertices)))
    err_fixed = np.abs(_wall_error(np.asarray(fixed.mesh.vertices)))
    assert np.percentile(err_fixed, 95) < 0.05 < np.percentile(err_ghost, 95)
    assert fixed.n_frames == len(frames) and fixed.total_s > 0
    loop.update_poses({}, removed=[100])
    assert len(loop) == len(frames) - 1 and loop.reintegrate().n_frames == len(frames) - 1
    # The module-level function does the same from frames + poses (by position or by index).
    by_pos = tsdf.reintegrate(frames, [f.T_W_C for f in frames], cfg)
    by_idx = tsdf.reintegrate(frames, {f.index: f.T_W_C for f in frames}, cfg)
    np.testing.assert_allclose(by_pos.mesh.vertices, fixed.mesh.vertices)
    np.testing.assert_allclose(by_idx.mesh.vertices, fixed.mesh.vertices)
    with pytest.raises(ValueError, match="poses for"):
        tsdf.reintegrate(frames, [frames[0].T_W_C], cfg)


def test_append_result_creates_appends_and_stamps(tmp_path) -> None:
    p1 = results.append_result("tsdf", {"f1_5cm": np.float64(0.5), "a": np.arange(2)}, tmp_path)
    p2 = results.append_result(
        "tsdf", {"f1_5cm": 0.7, "command": "custom", "c": [float("inf")]}, tmp_path
    )
    assert p1 == p2 and p1.name.endswith("-tsdf.json")
    recs = json.loads(p1.read_text())
    assert [r["f1_5cm"] for r in recs] == [0.5, 0.7] and recs[0]["a"] == [0, 1]
    assert recs[1]["command"] == "custom" and recs[0]["command"] and recs[1]["c"] == [None]
    assert recs[0]["machine"]["cpu_model"] and recs[0]["timestamp"].endswith("+00:00")
    assert sorted(p.name for p in tmp_path.iterdir()) == [p1.name]  # no temp or lock file
    assert p1.stat().st_mode & 0o777 == 0o644
    with pytest.raises(ValueError, match="kind"):
        results.append_result("../evil", {}, tmp_path)
    with pytest.raises(TypeError):
        results.append_result("tsdf", {"x": object()}, tmp_path)
    assert len(json.loads(p1.read_text())) == 2
    assert len(results.load_results(tmp_path)["tsdf"]) == 2


def test_cli_quality_and_loop_runs_on_a_small_synthetic_scene(tmp_path, capsys) -> None:
    """End to end with the real datasets, SLAM simulator and evaluation, at a tiny size."""
    pytest.importorskip("embreex")
    from ngm_service.bench.baselines import runs
    from ngm_service.datasets.slam_sim import SlamSimConfig

    scene = "synthetic:room?frames=12&width=96&height=72"
    argv = ["--scene", scene, "--voxel", "0.05", "--keyframe-every", "2", "--samples", "5000"]
    assert tsdf.main([*argv, "--json", "--record", "--results-dir", str(tmp_path)]) == 0
    (rec,) = json.loads(capsys.readouterr().out)
    assert rec["method"] == "tsdf" and rec["mode"] == "quality" and rec["n_frames"] == 6
    assert rec["f1_5cm"] > 0.6 and rec["ms_per_frame"] > 0 and rec["open3d"].startswith("0.")
    (saved,) = results.load_results(tmp_path)["tsdf"]
    assert saved["f1_5cm"] == rec["f1_5cm"] and "--voxel 0.05" in saved["command"]

    slam = SlamSimConfig(keyframe_every=3, drift_trans_m_per_m=0.05, drift_yaw_deg_per_m=4.0)
    (loop,) = runs.run_tsdf_loop(
        "synthetic:room?frames=24&width=96&height=72", 0.05, slam, 5000, series_points=1
    )
    assert loop["f1_after_update"] == loop["f1_drifted"] < loop["f1_reintegrated"] - 0.1
    assert loop["f1_reintegrated"] == pytest.approx(loop["f1_gt_poses"])  # correction="gt"
    assert loop["reintegrate_s"] > 0 and loop["loop_frame"] == 23
    assert [p["phase"] for p in loop["series"]] == ["drifted", "after_update", "reintegrated"]


def test_baselines_do_not_need_torch() -> None:
    code = (
        "import importlib.abc, sys\n"
        "class NoTorch(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'torch':\n"
        "            raise ImportError('torch is blocked')\n"
        "sys.meta_path.insert(0, NoTorch())\n"
        "from ngm_service.bench.baselines import fusion, plots, results, runs, tsdf\n"
        "assert 'torch' not in sys.modules\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
