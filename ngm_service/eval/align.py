"""Point-to-plane ICP (scipy cKDTree + linearised least squares), as open3d's in the protocol.

Each iteration pairs every source point with its nearest target point within
``max_correspondence_m`` (0.1 m), solves the small-angle linearisation of
``sum(((R p + t - q) . n_q)^2)`` for ``(omega, t)``, and composes the update; it stops after
``max_iter`` (100) iterations or when the update is below ``1e-7`` (rad / m).
"""

from __future__ import annotations

import numpy as np

from ngm_service.datasets.se3 import so3_exp


def icp_point_to_plane(
    source_pts: np.ndarray,
    target_pts: np.ndarray,
    target_normals: np.ndarray,
    *,
    max_correspondence_m: float = 0.1,
    max_iter: int = 100,
    init: np.ndarray | None = None,
) -> np.ndarray:
    """Rigid transform ``T`` (4x4) that moves ``source_pts`` onto the target surface.

    Args:
        source_pts: ``[N, 3]`` points to align (e.g. predicted mesh vertices).
        target_pts: ``[M, 3]`` target points (e.g. culled GT mesh vertices).
        target_normals: ``[M, 3]`` unit normals of the target points.
        max_correspondence_m: Largest accepted pair distance.
        max_iter: Iteration cap.
        init: Initial transform (identity by default).

    Returns:
        ``T`` such that ``T @ [p, 1]`` is aligned.
    """
    from scipy.spatial import cKDTree

    src = np.asarray(source_pts, dtype=np.float64)
    tgt = np.asarray(target_pts, dtype=np.float64)
    nrm = np.asarray(target_normals, dtype=np.float64)
    T = np.eye(4) if init is None else np.asarray(init, dtype=np.float64).copy()
    if len(src) < 6 or len(tgt) < 6:
        return T
    tree = cKDTree(tgt)
    for _ in range(max_iter):
        p = src @ T[:3, :3].T + T[:3, 3]
        dist, j = tree.query(p, distance_upper_bound=max_correspondence_m, workers=-1)
        ok = np.isfinite(dist)
        if ok.sum() < 6:
            break
        p, q, n = p[ok], tgt[j[ok]], nrm[j[ok]]
        A = np.concatenate([np.cross(p, n), n], axis=1)
        b = np.einsum("ij,ij->i", q - p, n)
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
        dT = np.eye(4)
        dT[:3, :3] = so3_exp(x[:3])
        dT[:3, 3] = x[3:]
        T = dT @ T
        if np.linalg.norm(x[:3]) < 1e-7 and np.linalg.norm(x[3:]) < 1e-7:
            break
    return T
