"""ATE after a rigid alignment (as evo's APE with --align) and TUM trajectory files."""

from __future__ import annotations

import numpy as np
import pytest

from ngm_service.datasets.se3 import so3_exp
from ngm_service.eval.trajectory import align_rigid, ate, read_tum, write_tum


def spiral(n: int = 60) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    a = np.linspace(0, 3, n)
    T[:, :3, 3] = np.stack([np.cos(a), np.sin(a), 0.1 * a], 1)
    for i in range(n):
        T[i, :3, :3] = so3_exp(np.array([0.0, 0.0, a[i]]))
    return T


def test_alignment_recovers_a_rigid_motion_and_the_ate_is_then_zero() -> None:
    gt = spiral()
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = so3_exp(np.array([0.3, -0.2, 1.1])), [2.0, -1.0, 0.5]
    est = np.linalg.inv(M)[None] @ gt  # the same trajectory in another world frame
    T = align_rigid(est[:, :3, 3], gt[:, :3, 3])
    np.testing.assert_allclose(T, M, atol=1e-9)
    r = ate(est, gt)
    assert r.rmse_m < 1e-9 and r.frames == 60
    assert r.path_m == pytest.approx(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())


def test_ate_is_the_rms_of_the_position_errors() -> None:
    gt = spiral(200)
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.01, (200, 3))
    noise -= noise.mean(0)  # no mean offset for the alignment to remove
    est = gt.copy()
    est[:, :3, 3] += noise
    r = ate(est, gt)
    assert r.rmse_m == pytest.approx(np.sqrt((noise**2).sum(1).mean()), rel=0.05)
    assert r.pct_path == pytest.approx(100 * r.rmse_m / r.path_m)
    with pytest.raises(ValueError, match="position arrays"):
        align_rigid(np.zeros((2, 3)), np.zeros((2, 3)))


def test_tum_files_round_trip_and_name_a_bad_line(tmp_path) -> None:
    gt = spiral(10)
    stamps = np.arange(10) * 0.033 + 1305031102.0
    path = tmp_path / "traj.txt"
    write_tum(path, stamps, gt)
    ts, T = read_tum(path)
    np.testing.assert_allclose(ts, stamps, atol=1e-6)
    np.testing.assert_allclose(T, gt, atol=1e-8)
    path.write_text(path.read_text() + "1.0 2.0 3.0\n")
    with pytest.raises(ValueError, match=r"traj\.txt:12: expected 8 values"):
        read_tum(path)
