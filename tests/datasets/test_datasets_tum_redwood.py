"""TUM RGB-D and Redwood readers, on folders written here and on the shared samples."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from ngm_service.datasets import open_dataset
from ngm_service.datasets.redwood import read_log_trajectory, write_log_trajectory
from ngm_service.datasets.se3 import matrix_to_quat, pose_from_tq
from ngm_service.datasets.tum import associate


def _write_tum(root, n: int = 4) -> list[np.ndarray]:
    """A tiny TUM folder: colour at 30 Hz, depth 5 ms later, GT at 100 Hz, one stray image."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, depths = ["# colour"], ["# depth"], []
    for i in range(n):
        t = 100.0 + i / 30
        rgb = np.full((12, 16, 3), 40 * i, dtype=np.uint8)
        d = np.full((12, 16), 5000 * (1 + i), dtype=np.uint16)
        d[0, 0] = 0
        Image.fromarray(rgb).save(root / "rgb" / f"{t:.6f}.png")
        Image.fromarray(d).save(root / "depth" / f"{t + 0.005:.6f}.png")
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        depths.append(d)
    rgb_lines.append("200.000000 rgb/stray.png")  # no depth near it: dropped
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    q = matrix_to_quat(pose_from_tq([0, 0, 0], [0.0, 0.0, np.sin(0.2), np.cos(0.2)])[:3, :3])
    for j in range(int(n / 30 * 100) + 5):
        t = 100.0 + j / 100
        gt.append(f"{t:.4f} {t - 100:.4f} 1.0 2.0 {q[0]} {q[1]} {q[2]} {q[3]}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return depths


def test_tum_sequence_association_depth_scale_and_poses(tmp_path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_tiny"
    depths = _write_tum(root)
    ds = open_dataset(f"tum:{root}")
    assert len(ds) == 4
    k = ds.intrinsics
    assert (k.fx, k.cx, k.width, k.height) == (517.3, 318.6, 16, 12)  # freiburg1 calibration
    f = ds[2]
    assert f.depth_m.dtype == np.float32 and f.depth_m[0, 0] == 0
    assert np.allclose(f.depth_m[1:, 1:], depths[2][1:, 1:] / 5000.0)
    assert f.rgb.shape == (12, 16, 3) and f.rgb[0, 0, 0] == 80
    assert f.timestamp_s == pytest.approx(100 + 2 / 30)
    assert f.T_W_C[0, 3] == pytest.approx(0.07, abs=0.006)  # nearest GT sample (10 ms grid)
    assert np.allclose(
        f.T_W_C[:3, :3], pose_from_tq([0, 0, 0], [0, 0, np.sin(0.2), np.cos(0.2)])[:3, :3]
    )
    sub = open_dataset(f"tum:{root}?stride=2&fx=600")
    assert len(sub) == 2 and sub.intrinsics.fx == 600.0


def test_association_is_nearest_within_tolerance_and_unique() -> None:
    j = associate([0.0, 0.01, 0.5, 1.0], [0.012, 0.985, 3.0], max_dt_s=0.02, unique=True)
    assert j.tolist() == [-1, 0, -1, 1]  # 0.0 loses 0.012 to the closer 0.01
    assert associate([0.0], [0.012], 0.02, unique=False).tolist() == [0]


def test_tum_single_image_pair(shared) -> None:
    folder = shared("open3d_rgbd_samples", "tum_single_frame")
    ds = open_dataset(f"tum:{folder}")
    assert len(ds) == 1 and np.array_equal(ds.poses_W_C[0], np.eye(4))
    f = ds[0]
    assert f.rgb.shape == (480, 640, 3) and f.depth_m.shape == (480, 640)
    assert 0.3 < np.median(f.depth_m[f.depth_m > 0]) < 6.0  # metres after /5000


def test_redwood_shared_sample(shared) -> None:
    folder = shared("open3d_rgbd_samples", "redwood_livingroom1_5frames")
    ds = open_dataset(f"redwood:{folder}")
    assert len(ds) == 5 and ds.intrinsics.fx == 525.0 and ds.intrinsics.cy == 239.5
    f = ds[4]
    assert f.rgb.shape == (480, 640, 3) and f.depth_m.dtype == np.float32
    assert 0.5 < np.median(f.depth_m[f.depth_m > 0]) < 5.0  # millimetres -> metres
    assert np.allclose(f.T_W_C[:3, :3] @ f.T_W_C[:3, :3].T, np.eye(3), atol=1e-6)
    # Depth of frame 0 warped into frame 1 agrees (the poses are camera-to-world, OpenCV).
    a, b = ds[0], ds[1]
    k = ds.intrinsics
    v, u = np.nonzero(a.depth_m > 0)
    z = a.depth_m[v, u]
    p_C = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    T = np.linalg.inv(b.T_W_C) @ a.T_W_C
    q = p_C @ T[:3, :3].T + T[:3, 3]
    ub = np.rint(q[:, 0] / q[:, 2] * k.fx + k.cx).astype(int)
    vb = np.rint(q[:, 1] / q[:, 2] * k.fy + k.cy).astype(int)
    ok = (ub >= 0) & (ub < 640) & (vb >= 0) & (vb < 480)
    db = b.depth_m[vb[ok], ub[ok]]
    good = db > 0
    assert np.median(np.abs(db[good] - q[ok, 2][good])) < 0.02


def test_redwood_folder_written_to_tmp(tmp_path) -> None:
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    for i in range(3):
        Image.fromarray(np.zeros((8, 10, 3), np.uint8)).save(tmp_path / "color" / f"{i:05d}.jpg")
        Image.fromarray(np.full((8, 10), 1500, np.uint16)).save(tmp_path / "depth" / f"{i:05d}.png")
    write_log_trajectory(tmp_path / "traj.log", poses)
    ids, back = read_log_trajectory(tmp_path / "traj.log")
    assert ids.tolist() == [0, 1, 2] and np.allclose(back, poses)
    ds = open_dataset(f"redwood:{tmp_path}")
    assert len(ds) == 3 and np.allclose(ds[2].depth_m, 1.5) and ds[2].T_W_C[0, 3] == 0.2
