"""Simulated SLAM output for any posed sequence: keyframes, odometry drift, one loop closure.

Model (all from the dataset's poses, no image is read while simulating):

* Keyframes: frame 0, then every ``keyframe_every`` frames and/or whenever the ground-truth
  motion since the last keyframe exceeds ``keyframe_trans_m`` or ``keyframe_rot_deg``; the loop
  frame is always a keyframe. Keyframe ids are frame indices.
* Drift, by odometry composition: keyframe ``k``'s estimate is the previous estimate composed
  with the true relative motion ``G_{k-1}^-1 G_k``, then perturbed about its own camera centre
  by a yaw ``psi_k = drift_yaw_deg_per_m * L_k * s_k`` about ``up_W`` and a shift
  ``e_k = drift_trans_m_per_m * L_k * u_k``, where ``L_k`` is the path length (m) of the step and
  ``s_k`` / ``u_k`` are unit-variance AR(1) random walks (correlation 0.9 per keyframe, vertical
  shift scaled by 0.3). Because later steps are composed onto earlier errors, yaw errors bend the
  rest of the path and the drift grows with path length. Frames are tracked exactly relative to
  their last keyframe: ``T(t) = D_k G_k^-1 G_t``.
* Loop closure at ``loop_frame``: a loop edge joins it to the earlier keyframe nearest in true
  position (at least ``min_loop_gap`` keyframes back), and one :class:`GraphUpdateEvent` restates
  every keyframe pose: the ground truth (``correction="gt"``), or a pose-graph optimisation of the
  drifted odometry edges plus the exact loop edge, first keyframe fixed (``correction="pgo"``).
  Later keyframes continue from the corrected estimate.
* Rigidity: every pose the simulator computes (odometry composition, drift perturbation,
  tracking, PGO output) is re-orthonormalised (``se3.orthonormalize``), and relative motions are
  taken between the nearest rigid ground-truth poses. Recordings ship rotations orthonormal only
  to a few 1e-4; composed as they are, that error (and round-off) would grow with the length of
  the sequence past what the service accepts. Poses the simulator passes through unchanged (the
  first keyframe, the ground truth of ``correction="gt"``) are sent as the dataset has them, and
  later poses compose onto their nearest rigid pose (what the service stores for them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ngm_service.datasets.base import Dataset
from ngm_service.datasets.events import FrameEvent, GraphUpdateEvent, PlannedKeyframe, Timeline
from ngm_service.datasets.pose_graph import PoseEdge, optimize_pose_graph
from ngm_service.datasets.se3 import inv, orthonormalize, rotation_angle_deg, so3_exp

FRONTEND_KEYFRAME_TRANS_M = 0.3
"""View-change keyframe threshold of the reference front-ends (``ngm-replay``, ``ngm-bench
live``): a keyframe also when the camera moved this far since the last one."""
FRONTEND_KEYFRAME_ROT_DEG = 10.0
"""... or turned this much. Visual SLAM front-ends insert keyframes on view change, not only by
time: a fast turn between two every-10th frames shows surfaces no keyframe sees (measured on a
four-room apartment at GT poses: keyframes every 10 frames F1 0.949, completion 0.912; with these
thresholds 56 instead of 30 keyframes, F1 0.968, completion 0.948)."""


@dataclass(frozen=True)
class SlamSimConfig:
    """Settings of :func:`simulate_slam` (see the module doc for the model).

    Attributes:
        keyframe_every: A keyframe every this many frames (None: motion thresholds only).
        keyframe_trans_m: New keyframe when the camera moved this far since the last one.
        keyframe_rot_deg: New keyframe when the camera turned this much since the last one.
        drift_trans_m_per_m: Translation drift rate (metres per metre travelled).
        drift_yaw_deg_per_m: Yaw drift rate (degrees per metre travelled).
        seed: Seed of the drift random walks.
        loop_frame: Frame of the loop closure; None: the last frame when the trajectory is a
            loop (``dataset.is_loop``, or ends within 0.5 m and 30 deg of its start), else none.
            A negative value disables loop closure.
        correction: ``"gt"`` or ``"pgo"`` (see module doc).
        up_W: World up axis for yaw drift.
        min_loop_gap: Loop partner at least this many keyframes before the loop keyframe.
        loop_sigma_m: Loop-edge standard deviation for PGO (metres).
        loop_sigma_deg: Loop-edge standard deviation for PGO (degrees).
    """

    keyframe_every: int | None = 10
    keyframe_trans_m: float | None = None
    keyframe_rot_deg: float | None = None
    drift_trans_m_per_m: float = 0.02
    drift_yaw_deg_per_m: float = 0.5
    seed: int = 0
    loop_frame: int | None = None
    correction: Literal["gt", "pgo"] = "gt"
    up_W: tuple[float, float, float] = (0.0, 0.0, 1.0)
    min_loop_gap: int = 5
    loop_sigma_m: float = 0.005
    loop_sigma_deg: float = 0.2


def is_loop_trajectory(poses_W_C: np.ndarray, max_m: float = 0.5, max_deg: float = 30.0) -> bool:
    """True when the last pose is within ``max_m`` and ``max_deg`` of the first."""
    if len(poses_W_C) < 3:
        return False
    a, b = poses_W_C[0], poses_W_C[-1]
    d = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    return d <= max_m and float(rotation_angle_deg(a[:3, :3].T @ b[:3, :3])) <= max_deg


def select_keyframes(poses_W_C: np.ndarray, cfg: SlamSimConfig, force: tuple[int, ...] = ()):
    """Frame indices of the keyframes (sorted, always starting with 0)."""
    if cfg.keyframe_every is None and cfg.keyframe_trans_m is None and cfg.keyframe_rot_deg is None:
        raise ValueError("set keyframe_every or a motion threshold")
    kfs, last = [0], 0
    forced = {int(f) for f in force}
    for t in range(1, len(poses_W_C)):
        rel = inv(poses_W_C[last]) @ poses_W_C[t]
        moved_m = float(np.linalg.norm(rel[:3, 3]))
        turned_deg = float(rotation_angle_deg(rel[:3, :3]))
        new = t in forced
        new |= cfg.keyframe_every is not None and t - last >= cfg.keyframe_every
        new |= cfg.keyframe_trans_m is not None and moved_m >= cfg.keyframe_trans_m
        new |= cfg.keyframe_rot_deg is not None and turned_deg >= cfg.keyframe_rot_deg
        if new:
            kfs.append(t)
            last = t
    return kfs


def _ar1(rng: np.random.Generator, n: int, dim: int, rho: float = 0.9) -> np.ndarray:
    out = np.empty((n, dim))
    x = rng.standard_normal(dim)
    for k in range(n):
        x = rho * x + np.sqrt(1.0 - rho * rho) * rng.standard_normal(dim)
        out[k] = x
    return out


def simulate_slam(dataset: Dataset, cfg: SlamSimConfig | None = None) -> Timeline:
    """Simulate a SLAM front-end on ``dataset`` and return its event timeline.

    Args:
        dataset: Any dataset; only ``poses_W_C`` (and ``timestamps_s`` if present) are read here.
        cfg: Settings; defaults to ``SlamSimConfig()``.

    Returns:
        A deterministic :class:`Timeline`; keyframe images are loaded while iterating it.
    """
    cfg = cfg or SlamSimConfig()
    if cfg.correction not in ("gt", "pgo"):
        raise ValueError(f"correction must be 'gt' or 'pgo', got {cfg.correction!r}")
    G = np.asarray(dataset.poses_W_C, dtype=np.float64)
    G_rigid = orthonormalize(G)  # inv() is a transpose: exact only for orthonormal rotations
    n = len(G)
    stamps = getattr(dataset, "timestamps_s", None)
    stamps = np.arange(n) / 30.0 if stamps is None else np.asarray(stamps, dtype=np.float64)
    loop = cfg.loop_frame
    if loop is None:
        flag = getattr(dataset, "is_loop", None)
        looped = bool(flag) if flag is not None else is_loop_trajectory(G)
        loop = n - 1 if looped else -1
    if loop >= n:
        raise ValueError(f"loop_frame {loop} beyond the last frame {n - 1}")
    kfs = select_keyframes(G, cfg, force=(loop,) if loop > 0 else ())
    rng = np.random.default_rng(cfg.seed)
    s = _ar1(rng, len(kfs), 1)[:, 0]
    u = _ar1(rng, len(kfs), 3) / np.sqrt(3.0)
    up = np.asarray(cfg.up_W, dtype=np.float64)
    up = up / np.linalg.norm(up)

    plan: list = []
    est: dict[int, np.ndarray] = {}  # current (rigid) estimate of every keyframe pose
    edges: list[tuple[int, int, str]] = []
    kf_pos = {f: n_k for n_k, f in enumerate(kfs)}
    last_kf, seq = None, 0
    for t in range(n):
        if t in kf_pos:
            k = kf_pos[t]
            if last_kf is None:
                D = G[t].copy()  # sent as the dataset has it
                est[t] = G_rigid[t].copy()
            else:
                step = inv(G_rigid[last_kf]) @ G_rigid[t]
                D = est[last_kf] @ step
                L = float(np.linalg.norm(step[:3, 3]))
                yaw = np.radians(cfg.drift_yaw_deg_per_m) * L * s[k]
                u_v = float(u[k] @ up) * up  # vertical part, damped
                e = cfg.drift_trans_m_per_m * L * (u[k] - 0.7 * u_v)
                D[:3, :3] = so3_exp(up * yaw) @ D[:3, :3]
                D[:3, 3] = D[:3, 3] + e
                D = orthonormalize(D)  # composed again at the next keyframe: keep it rigid
                est[t] = D
                edges.append((last_kf, t, "odom"))
            plan.append(PlannedKeyframe(t, t, D.copy(), G[t].copy()))
            if t == loop:
                seq += 1
                plan.append(_loop_update(G, G_rigid, kfs[: k + 1], est, edges, cfg, seq))
            last_kf = t
        T_track = orthonormalize(est[last_kf] @ inv(G_rigid[last_kf]) @ G_rigid[t])
        plan.append(FrameEvent(t, float(stamps[t]), T_track))
    return Timeline(dataset, plan, n)


def _loop_update(G, G_rigid, kf_ids, est, edges, cfg, seq) -> GraphUpdateEvent:
    loop_id = kf_ids[-1]
    candidates = kf_ids[: max(0, len(kf_ids) - cfg.min_loop_gap)]
    if not candidates:
        raise ValueError(f"loop frame {loop_id} has no keyframe {cfg.min_loop_gap} keyframes back")
    dist = [np.linalg.norm(G[c][:3, 3] - G[loop_id][:3, 3]) for c in candidates]
    partner = candidates[int(np.argmin(dist))]
    edges.append((partner, loop_id, "loop"))
    if cfg.correction == "gt":
        corrected = {f: G[f].copy() for f in kf_ids}  # sent as the dataset has them
        rigid = {f: G_rigid[f].copy() for f in kf_ids}
    else:
        idx = {f: i for i, f in enumerate(kf_ids)}
        init = np.array([est[f] for f in kf_ids])
        pe = []
        for a, b, kind in edges:
            if kind == "odom":
                Z = inv(est[a]) @ est[b]
                step = max(np.linalg.norm(Z[:3, 3]), 1e-3)
                sig_t = max(cfg.drift_trans_m_per_m * step, 1e-4)
                sig_r = max(np.radians(cfg.drift_yaw_deg_per_m) * step, 1e-5)
                pe.append(PoseEdge(idx[a], idx[b], Z, 1.0 / sig_t, 1.0 / sig_r))
            else:
                Z = inv(G_rigid[a]) @ G_rigid[b]
                w_r = 1.0 / np.radians(cfg.loop_sigma_deg)
                pe.append(PoseEdge(idx[a], idx[b], Z, 1.0 / cfg.loop_sigma_m, w_r))
        opt = optimize_pose_graph(init, pe, fixed=(0,))
        opt = orthonormalize(opt)  # LM steps compose onto the initial poses
        corrected = {f: opt[i] for i, f in enumerate(kf_ids)}
        rigid = corrected
    est.update(rigid)
    return GraphUpdateEvent(
        seq=seq, poses={f: T.copy() for f, T in corrected.items()}, removed=[], edges=list(edges)
    )
