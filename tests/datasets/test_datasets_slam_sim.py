"""Simulated SLAM: keyframes, drift, loop-closure corrections, determinism, laziness."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ngm_service.datasets import open_dataset
from ngm_service.datasets.events import FrameEvent, GraphUpdateEvent, KeyframeEvent
from ngm_service.datasets.pose_graph import PoseEdge, optimize_pose_graph
from ngm_service.datasets.se3 import inv, so3_exp
from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam

SPEC = "synthetic:apartment?seed=0&frames=120&width=32&height=24"


class _Spy:
    """Wraps a dataset and counts image loads."""

    def __init__(self, ds) -> None:
        self.ds, self.loads = ds, 0
        self.name, self.is_loop = ds.name, True

    poses_W_C = property(lambda self: self.ds.poses_W_C)
    timestamps_s = property(lambda self: self.ds.timestamps_s)
    intrinsics = property(lambda self: self.ds.intrinsics)
    gt_mesh_path = None

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i):
        self.loads += 1
        return self.ds[i]


def test_gt_correction_returns_the_ground_truth_poses() -> None:
    ds = _Spy(open_dataset(SPEC))
    tl = simulate_slam(ds, SlamSimConfig(keyframe_every=10, drift_yaw_deg_per_m=2.0))
    kf = tl.keyframes  # no image is loaded for this
    assert ds.loads == 0
    assert kf.ids[0] == 0 and kf.ids[-1] == 119 and len(kf.ids) == 13  # loop frame forced
    gt = ds.poses_W_C[kf.ids]
    assert np.allclose(kf.T_W_C_gt, gt)
    err = np.linalg.norm(kf.T_W_C_inserted[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err[0] == 0 and err[-1] > 0.05  # drift grows along the path
    assert np.all(np.diff(err[::4]) > -0.02)
    assert np.allclose(kf.T_W_C_final, gt, atol=1e-12)
    (upd,) = tl.graph_updates
    assert upd.seq == 1 and sorted(upd.poses) == kf.ids.tolist() and upd.removed == []
    assert (0, 119, "loop") in upd.edges or any(e[2] == "loop" and e[1] == 119 for e in upd.edges)


def test_pgo_correction_gets_close_to_ground_truth() -> None:
    ds = open_dataset(SPEC)
    ratios = []
    for seed in range(4):
        cfg = SlamSimConfig(keyframe_every=10, correction="pgo", drift_yaw_deg_per_m=2.0, seed=seed)
        kf = simulate_slam(ds, cfg).keyframes
        drift = np.linalg.norm(kf.T_W_C_inserted[:, :3, 3] - kf.T_W_C_gt[:, :3, 3], axis=1)
        after = np.linalg.norm(kf.T_W_C_final[:, :3, 3] - kf.T_W_C_gt[:, :3, 3], axis=1)
        assert after[0] == 0 and after[-1] < 0.02  # anchored start, loop edge satisfied
        assert after.mean() < 0.7 * drift.mean()
        ratios.append(after.mean() / drift.mean())
    assert np.median(ratios) < 0.3


def test_timeline_is_deterministic_lazy_and_ordered() -> None:
    ds = _Spy(open_dataset(SPEC))
    cfg = SlamSimConfig(keyframe_every=15, seed=7)
    a = list(simulate_slam(ds, cfg))
    assert ds.loads == 9  # only keyframe images are loaded
    b = list(simulate_slam(ds, cfg))
    assert [type(e) for e in a] == [type(e) for e in b]
    for x, y in zip(a, b, strict=True):
        if isinstance(x, KeyframeEvent):
            assert np.array_equal(x.frame.T_W_C, y.frame.T_W_C)
            assert np.array_equal(x.frame.rgb, y.frame.rgb)
        elif isinstance(x, FrameEvent):
            assert np.array_equal(x.T_W_C, y.T_W_C)
    frames = [e for e in a if isinstance(e, FrameEvent)]
    assert [e.frame_index for e in frames] == list(range(120))
    kf0 = next(e for e in a if isinstance(e, KeyframeEvent))
    assert np.array_equal(kf0.frame.T_W_C, ds.poses_W_C[0])
    # At the loop frame: keyframe, then graph update, then the (corrected) frame pose.
    i = next(k for k, e in enumerate(a) if isinstance(e, GraphUpdateEvent))
    assert isinstance(a[i - 1], KeyframeEvent) and a[i - 1].keyframe_id == 119
    assert isinstance(a[i + 1], FrameEvent) and np.allclose(a[i + 1].T_W_C, ds.poses_W_C[119])
    seven = simulate_slam(ds, cfg).keyframes.T_W_C_inserted
    eight = simulate_slam(ds, SlamSimConfig(keyframe_every=15, seed=8)).keyframes.T_W_C_inserted
    assert not np.allclose(seven[4], eight[4])


def test_motion_threshold_keyframes_and_no_loop() -> None:
    ds = open_dataset(SPEC)
    cfg = SlamSimConfig(
        keyframe_every=None, keyframe_trans_m=0.5, keyframe_rot_deg=20, loop_frame=-1
    )
    tl = simulate_slam(ds, cfg)
    ids = tl.keyframes.ids
    P = ds.poses_W_C
    for a, b in itertools.pairwise(ids):
        assert np.linalg.norm(P[b][:3, 3] - P[a][:3, 3]) < 0.7
    assert tl.graph_updates == []
    with pytest.raises(ValueError):
        simulate_slam(ds, SlamSimConfig(correction="magic"))  # type: ignore[arg-type]


def test_pose_graph_with_exact_measurements_recovers_the_truth() -> None:
    rng = np.random.default_rng(0)
    K = 8
    truth = np.stack([np.eye(4)] * K)
    for k in range(1, K):
        step = np.eye(4)
        step[:3, :3] = so3_exp(rng.normal(0, 0.2, 3))
        step[:3, 3] = rng.normal(0, 0.5, 3)
        truth[k] = truth[k - 1] @ step
    edges = [PoseEdge(k, k + 1, inv(truth[k]) @ truth[k + 1]) for k in range(K - 1)]
    edges.append(PoseEdge(0, K - 1, inv(truth[0]) @ truth[K - 1]))
    init = truth.copy()
    init[1:, :3, 3] += rng.normal(0, 0.2, (K - 1, 3))
    out = optimize_pose_graph(init, edges, fixed=(0,))
    assert np.allclose(out, truth, atol=1e-6)
