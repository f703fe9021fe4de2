"""Trajectory accuracy as SLAM papers report it: absolute trajectory error (ATE) after a rigid
alignment, and TUM trajectory files.

The alignment is Horn's / Umeyama's closed form without scale (SE(3), as evo's ``evo_ape
--align``): the rotation and translation that best map the estimated positions onto the
ground-truth ones in the least-squares sense; the ATE RMSE is the RMSE of the position
residuals after it. TUM files hold one pose per line, ``timestamp tx ty tz qx qy qz qw``
(camera-to-world, quaternion scalar last), which evo and the TUM tools read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ngm_service.datasets.se3 import matrix_to_quat, pose_from_tq


@dataclass(frozen=True)
class Ate:
    """ATE of a trajectory against ground truth.

    Attributes:
        rmse_m: RMSE of the aligned position errors, metres.
        max_m: Largest aligned position error, metres.
        path_m: Length of the ground-truth path, metres.
        frames: Poses compared.
        T_align: float64 ``[4, 4]`` that maps the estimate onto the ground truth.
    """

    rmse_m: float
    max_m: float
    path_m: float
    frames: int
    T_align: np.ndarray

    @property
    def pct_path(self) -> float:
        """RMSE as a percentage of the path length (nan for a path of length 0)."""
        return 100.0 * self.rmse_m / self.path_m if self.path_m > 0 else float("nan")


def align_rigid(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> np.ndarray:
    """float64 ``[4, 4]`` rigid transform (no scale) minimising ``sum |T est - gt|^2``.

    Raises:
        ValueError: Shapes differ, or fewer than 3 points.
    """
    a, b = np.asarray(est_xyz, np.float64), np.asarray(gt_xyz, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
        raise ValueError(f"expected two [N >= 3, 3] position arrays, got {a.shape} and {b.shape}")
    ma, mb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - mb).T @ (a - ma))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0  # a reflection is not a rotation
    R = U @ D @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mb - R @ ma
    return T


def ate(est_T_W_C: np.ndarray, gt_T_W_C: np.ndarray) -> Ate:
    """ATE of estimated camera poses against ground truth, pose by pose (same frames)."""
    est, gt = np.asarray(est_T_W_C, np.float64), np.asarray(gt_T_W_C, np.float64)
    T = align_rigid(est[:, :3, 3], gt[:, :3, 3])
    moved = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(moved - gt[:, :3, 3], axis=1)
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    return Ate(float(np.sqrt(np.mean(err**2))), float(err.max()), path, len(est), T)


def write_tum(path: str | Path, timestamps_s: np.ndarray, T_W_C: np.ndarray) -> None:
    """Write poses as a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``)."""
    T = np.asarray(T_W_C, np.float64)
    q = matrix_to_quat(T[:, :3, :3])
    with open(path, "w", encoding="utf-8") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for ts, t, qq in zip(np.asarray(timestamps_s, np.float64), T[:, :3, 3], q, strict=True):
            f.write(f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in (*t, *qq)) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (float64 ``[N]``) and camera-to-world poses (``[N, 4, 4]``) of a TUM file.

    Raises:
        ValueError: A line without 8 numbers (the file and line are named).
    """
    stamps, poses = [], []
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        v = line.split()
        if len(v) != 8:
            raise ValueError(f"{path}:{n}: expected 8 values (timestamp tx ty tz qx qy qz qw)")
        x = np.asarray(v, np.float64)
        stamps.append(x[0])
        poses.append(pose_from_tq(x[1:4], x[4:8]))
    return np.asarray(stamps), np.asarray(poses).reshape(-1, 4, 4)
