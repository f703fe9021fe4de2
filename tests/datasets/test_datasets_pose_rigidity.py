"""Composed poses stay rigid: se3.orthonormalize and the SLAM simulator on loose rotations.

Real recordings ship rotations orthonormal only to about 4e-4; the simulator composes them
along the whole sequence, and without re-orthonormalisation the error grows with its length.
"""

from __future__ import annotations

import numpy as np
import pytest

from ngm_schemas import ROTATION_TOL, rotation_error
from ngm_service.datasets.events import FrameEvent
from ngm_service.datasets.se3 import inv, nearest_rotation, orthonormalize, so3_exp
from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam

LOOSE = 4e-4
"""Orthonormality error of the rotations of a real Kinect sequence as shipped."""


def _loosen(R: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """``R (I + E)`` with a random general (not skew) ``E`` scaled to error ``eps``."""
    E = rng.uniform(-1.0, 1.0, (3, 3))
    E *= eps / np.abs(E + E.T).max()  # (I + E)ᵀ(I + E) − I = E + Eᵀ + O(eps²)
    return R @ (np.eye(3) + E)


def _errors(T: np.ndarray) -> np.ndarray:
    return np.array([rotation_error(t) for t in np.asarray(T).reshape(-1, 4, 4)])


def test_loosen_produces_the_intended_error() -> None:
    rng = np.random.default_rng(0)
    errs = [rotation_error(_loosen(so3_exp(rng.normal(size=3)), LOOSE, rng)) for _ in range(200)]
    assert min(errs) > LOOSE * 0.99 and max(errs) < LOOSE * 1.01


def test_orthonormalize_keeps_translation_and_removes_only_the_symmetric_part() -> None:
    rng = np.random.default_rng(1)
    R = so3_exp(rng.normal(size=(5, 3)))
    S = rng.uniform(-1e-3, 1e-3, (5, 3, 3))
    T = np.zeros((5, 4, 4))
    T[:, :3, :3] = R @ (np.eye(3) + S + np.swapaxes(S, -1, -2))  # scale and shear, no rotation
    T[:, :3, 3] = rng.normal(size=(5, 3))
    T[:, 3, 3] = 1.0
    P = orthonormalize(T)
    assert _errors(P).max() < 1e-14
    np.testing.assert_allclose(np.linalg.det(P[:, :3, :3]), 1.0, atol=1e-14)
    np.testing.assert_allclose(P[:, :3, :3], R, atol=1e-6)  # second order in S only
    np.testing.assert_array_equal(P[:, :3, 3], T[:, :3, 3])
    np.testing.assert_array_equal(P[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (5, 1)))
    np.testing.assert_allclose(orthonormalize(P), P, atol=1e-15)  # idempotent


def test_nearest_rotation_of_a_reflection_is_proper() -> None:
    R = nearest_rotation(np.diag([1.0, 1.0, -1.0]))
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_composing_10000_loose_steps_stays_orthonormal() -> None:
    rng = np.random.default_rng(2)
    raw = np.eye(4)
    kept = np.eye(4)
    for _ in range(10_000):
        step = np.eye(4)
        step[:3, :3] = _loosen(so3_exp(rng.normal(scale=0.05, size=3)), LOOSE, rng)
        step[:3, 3] = rng.normal(scale=0.01, size=3)
        raw = raw @ step
        kept = orthonormalize(kept @ step)
        assert rotation_error(kept) < 1e-6
    # Without it the chain leaves the service's tolerance: what ngm-replay ran into.
    assert rotation_error(raw) > ROTATION_TOL


class _Trajectory:
    """A pose-only dataset (the simulator reads no image)."""

    name = "loose"
    is_loop = False
    gt_mesh_path = None
    intrinsics = None

    def __init__(self, poses_W_C: np.ndarray) -> None:
        self.poses_W_C = poses_W_C
        self.timestamps_s = np.arange(len(poses_W_C)) / 30.0

    def __len__(self) -> int:
        return len(self.poses_W_C)


def _loose_trajectory(n: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth random walk of ``n`` poses whose rotations are off orthonormal by ``LOOSE``."""
    w = np.cumsum(rng.normal(scale=0.02, size=(n, 3)), axis=0)
    G = np.zeros((n, 4, 4))
    G[:, :3, :3] = [_loosen(R, LOOSE, rng) for R in so3_exp(w)]
    G[:, :3, 3] = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    G[:, 3, 3] = 1.0
    return G


@pytest.mark.parametrize("drift", [0.0, 1.0])
def test_simulated_slam_poses_stay_orthonormal_over_10000_frames(drift: float) -> None:
    G = _loose_trajectory(10_000, np.random.default_rng(3))
    cfg = SlamSimConfig(
        keyframe_every=1,
        drift_trans_m_per_m=0.02 * drift,
        drift_yaw_deg_per_m=0.5 * drift,
        loop_frame=-1,
    )
    timeline = simulate_slam(_Trajectory(G), cfg)
    kf = timeline.keyframes
    assert len(kf.ids) == 10_000
    # Keyframe 0 is sent as the file has it; every later one is composed.
    assert rotation_error(kf.T_W_C_inserted[0]) == pytest.approx(LOOSE, rel=0.01)
    assert _errors(kf.T_W_C_inserted[1:]).max() < 1e-6
    events = timeline.iter_events(load_frames=False)
    frames = [e.T_W_C for e in events if isinstance(e, FrameEvent)]
    assert len(frames) == 10_000 and _errors(np.array(frames)).max() < 1e-6
    if drift == 0.0:  # no drift: later estimates are the nearest rigid ground truth
        dev = inv(orthonormalize(G[1:])) @ kf.T_W_C_inserted[1:]
        assert np.abs(dev - np.eye(4)).max() < 1e-9


def test_pgo_output_is_orthonormal() -> None:
    rng = np.random.default_rng(4)
    n = 60
    t = np.linspace(0.0, 2.0 * np.pi, n)
    G = np.zeros((n, 4, 4))
    yaw = np.stack([np.zeros(n), np.zeros(n), t], axis=1)
    G[:, :3, :3] = [_loosen(R, LOOSE, rng) for R in so3_exp(yaw)]
    G[:, :3, 3] = np.stack([np.cos(t), np.sin(t), np.zeros(n)], axis=1)
    G[:, 3, 3] = 1.0
    cfg = SlamSimConfig(
        keyframe_every=3, correction="pgo", drift_yaw_deg_per_m=2.0, loop_frame=n - 1
    )
    timeline = simulate_slam(_Trajectory(G), cfg)
    (upd,) = timeline.graph_updates
    assert _errors(np.array(list(upd.poses.values()))).max() < 1e-6
