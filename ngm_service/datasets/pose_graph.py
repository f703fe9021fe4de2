"""A small SE(3) pose-graph optimiser (numpy Levenberg-Marquardt), used by the SLAM simulator.

Each node is a pose ``T_W_i``; each edge ``(i, j, Z_ij)`` measures the relative pose
``T_W_i^-1 T_W_j``. The residual of an edge is ``E = Z_ij^-1 T_W_i^-1 T_W_j`` written as
``(w_t * t(E), w_r * log(R(E)))``. Nodes are parameterised as a right perturbation of their
initial value, ``T_W_i = T0_W_i Exp(dw_i, dt_i)``; the listed fixed nodes do not move (gauge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ngm_service.datasets.se3 import inv, so3_exp


@dataclass(frozen=True)
class PoseEdge:
    """One relative-pose measurement ``Z_ij ~ T_W_i^-1 T_W_j``.

    Attributes:
        i: Index of the first node.
        j: Index of the second node.
        Z_ij: Measured relative pose, 4x4.
        weight_trans: Residual weight per metre (1 / sigma_m).
        weight_rot: Residual weight per radian (1 / sigma_rad).
    """

    i: int
    j: int
    Z_ij: np.ndarray
    weight_trans: float = 1.0
    weight_rot: float = 1.0


def _log_small(R: np.ndarray) -> np.ndarray:
    """Vectorised SO(3) log for rotations away from pi (the residual regime)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(c)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    s = np.sin(theta)
    k = np.where(theta < 1e-6, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(s < 1e-12, 1.0, s)))
    return v * k[..., None]


def _apply(T0: np.ndarray, x: np.ndarray) -> np.ndarray:
    d = x.reshape(-1, 6)
    T = np.zeros_like(T0)
    T[:, :3, :3] = T0[:, :3, :3] @ so3_exp(d[:, :3])
    T[:, :3, 3] = T0[:, :3, 3] + np.einsum("kij,kj->ki", T0[:, :3, :3], d[:, 3:])
    T[:, 3, 3] = 1.0
    return T


def optimize_pose_graph(
    poses_init: np.ndarray,
    edges: list[PoseEdge],
    fixed: tuple[int, ...] = (0,),
    max_iter: int = 50,
) -> np.ndarray:
    """Minimise the weighted edge residuals over the free nodes (Levenberg-Marquardt).

    The per-edge Jacobian blocks come from central differences, vectorised over all edges
    (12 residual evaluations per iteration); the normal equations are solved densely, which
    suits graphs of up to a few hundred keyframes.

    Args:
        poses_init: ``[K, 4, 4]`` initial poses (also the linearisation point).
        edges: Relative-pose measurements.
        fixed: Node indices held at their initial pose.
        max_iter: Iteration cap.

    Returns:
        ``[K, 4, 4]`` optimised poses.
    """
    T0 = np.asarray(poses_init, dtype=np.float64)
    K = len(T0)
    free = np.array([k for k in range(K) if k not in set(fixed)], dtype=np.int64)
    if len(free) == 0 or not edges:
        return T0.copy()
    ii = np.array([e.i for e in edges])
    jj = np.array([e.j for e in edges])
    Zinv = inv(np.array([e.Z_ij for e in edges]))
    w = np.concatenate(
        [
            np.repeat([[e.weight_trans] for e in edges], 3, 1),
            np.repeat([[e.weight_rot] for e in edges], 3, 1),
        ],
        axis=1,
    )

    def edge_res(xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
        E = Zinv @ inv(_apply(T0[ii], xi)) @ _apply(T0[jj], xj)
        return w * np.concatenate([E[:, :3, 3], _log_small(E[:, :3, :3])], axis=1)

    x = np.zeros((K, 6))
    r = edge_res(x[ii], x[jj])
    cost = float((r**2).sum())
    lam = 1e-4
    col = -np.ones(K, dtype=np.int64)
    col[free] = np.arange(len(free))
    n = 6 * len(free)
    eps = 1e-6
    for _ in range(max_iter):
        Ji = np.empty((len(edges), 6, 6))
        Jj = np.empty((len(edges), 6, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            Ji[:, :, k] = (edge_res(x[ii] + d, x[jj]) - edge_res(x[ii] - d, x[jj])) / (2 * eps)
            Jj[:, :, k] = (edge_res(x[ii], x[jj] + d) - edge_res(x[ii], x[jj] - d)) / (2 * eps)
        H = np.zeros((n, n))
        g = np.zeros(n)
        for nodes_a, Ja in ((ii, Ji), (jj, Jj)):
            ca = col[nodes_a]
            for nodes_b, Jb in ((ii, Ji), (jj, Jj)):
                cb = col[nodes_b]
                blocks = np.einsum("eki,ekj->eij", Ja, Jb)
                for e in np.flatnonzero((ca >= 0) & (cb >= 0)):
                    H[6 * ca[e] : 6 * ca[e] + 6, 6 * cb[e] : 6 * cb[e] + 6] += blocks[e]
            ge = np.einsum("eki,ek->ei", Ja, r)
            for e in np.flatnonzero(ca >= 0):
                g[6 * ca[e] : 6 * ca[e] + 6] += ge[e]
        while True:
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), -g)
            x_new = x.copy()
            x_new[free] += step.reshape(-1, 6)
            r_new = edge_res(x_new[ii], x_new[jj])
            cost_new = float((r_new**2).sum())
            if cost_new <= cost or lam > 1e8:
                break
            lam *= 10.0
        if cost_new > cost:
            break
        converged = cost - cost_new <= 1e-12 * max(cost, 1e-30) or np.abs(step).max() < 1e-10
        x, r, cost, lam = x_new, r_new, cost_new, max(lam / 10.0, 1e-9)
        if converged:
            break
    return _apply(T0, x.reshape(-1))
