"""The ``ngm-slam`` front-end without a service: odometry of synthetic frame pairs with known
motion, the reduced resolution, keyframes and trajectory of a short sequence against ground
truth, and lost tracking that stops the run instead of building a wrong map."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("open3d")

from ngm_frontends.slam import Frontend, SlamConfig, TrackingLost
from ngm_frontends.slam_tracking import Tracker, TrackingConfig, reduce
from ngm_service.datasets import open_dataset
from ngm_service.datasets.se3 import rotation_angle_deg
from ngm_service.eval.trajectory import ate

SPEC = "synthetic:room?frames=120&width=320&height=240"


def K_of(frame) -> np.ndarray:
    k = frame.intrinsics
    return np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1.0]])


@pytest.mark.parametrize("noise", [0, 1])
def test_odometry_recovers_a_known_motion(noise: int) -> None:
    ds = open_dataset(f"{SPEC}&noise={noise}")
    tracker = Tracker()
    for i, j in ((10, 11), (50, 51), (70, 73)):  # 8 cm; 23 cm: from the ORB + PnP pose
        a, b = ds[i], ds[j]
        T_A_B = np.linalg.inv(a.T_W_C) @ b.T_W_C  # frame b in keyframe a
        odo = tracker.track(tracker.prepare(b.rgb, b.depth_m, K_of(b)),
                            tracker.prepare(a.rgb, a.depth_m, K_of(a)), np.eye(4))  # fmt: skip
        assert odo.ok, (odo.fitness, odo.rmse_m)
        err = np.linalg.inv(T_A_B) @ odo.T_K_F
        assert np.linalg.norm(err[:3, 3]) < 0.01, f"frames {i}-{j}: {err[:3, 3]}"
        assert float(rotation_angle_deg(err[:3, :3])) < 0.5


def test_reduced_frames_project_points_where_the_full_ones_do() -> None:
    rgb = np.zeros((480, 640, 3), np.uint8)
    depth = np.ones((480, 640), np.float32)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    color, d, Kr = reduce(rgb, depth, K, 320)
    assert color.shape == (240, 320, 3) and d.shape == (240, 320)
    p = np.array([0.3, -0.2, 2.0])
    full = (K @ p)[:2] / p[2]
    half = (Kr @ p)[:2] / p[2]
    np.testing.assert_allclose(half, (full + 0.5) / 2 - 0.5)


def test_a_short_sequence_tracks_close_to_ground_truth() -> None:
    ds = open_dataset(f"{SPEC}&noise=1")
    sent: list[int] = []
    front = Frontend(lambda kid, f, T: sent.append(kid), lambda f, T: None)
    for i in range(60):
        assert front.process(ds[i])
    s = front.stats
    assert s.tracked == 60 and s.lost == 0 and sent == list(range(s.keyframes))
    assert 2 <= s.keyframes <= 30
    gt = np.stack([ds[i].T_W_C for i in s.frame_ids])
    r = ate(s.trajectory_W_C(), gt)
    assert r.rmse_m < 0.03, r


def test_keyframes_a_few_apart_get_skip_edges_that_match_ground_truth() -> None:
    ds = open_dataset(f"{SPEC}&noise=1")
    front = Frontend(lambda *a: None, lambda *a: None)
    for i in range(60):
        front.process(ds[i])
    front.finish()
    s, edges = front.stats, front.closer.graph.edges
    skips = [e for e in edges if e.skip]
    assert skips and front.closer.skips == len(skips)
    assert all(e.kind == "covisibility" and e.source - e.target in (2, 3) for e in skips)
    for e in skips:
        T_W_s = ds[s.keyframe_frame[e.source]].T_W_C
        T_W_t = ds[s.keyframe_frame[e.target]].T_W_C
        err = np.linalg.inv(np.linalg.inv(T_W_t) @ T_W_s) @ e.T_t_s
        assert np.linalg.norm(err[:3, 3]) < 0.02 and rotation_angle_deg(err[:3, :3]) < 1.0


def test_frames_that_cannot_be_tracked_are_lost_and_then_stop_the_run() -> None:
    ds = open_dataset(SPEC)
    front = Frontend(lambda *a: None, lambda *a: None, SlamConfig(max_lost=3))
    assert front.process(ds[0]) and front.process(ds[1])
    blank = dataclasses.replace(ds[2], depth_m=np.zeros_like(ds[2].depth_m))  # no depth at all
    assert not front.process(blank) and front.stats.lost == 1
    assert front.process(ds[3]), "tracking resumes against the keyframe"
    with pytest.raises(TrackingLost, match="3 frames in a row"):
        for _ in range(3):
            front.process(blank)
    assert front.stats.lost == 4


def test_odometry_on_kinect_noise_frames_of_a_real_sequence(shared) -> None:
    """Augmented ICL-NUIM living room 1 (Redwood layout, simulated Kinect noise, holes): the
    last four frames against the first, from the identity, within 1 cm and 0.3 degrees."""
    ds = open_dataset(f"redwood:{shared('open3d_rgbd_samples', 'redwood_livingroom1_5frames')}")
    tracker = Tracker()
    key = tracker.prepare(ds[0].rgb, ds[0].depth_m, K_of(ds[0]))
    for j in range(1, 5):
        b = ds[j]
        odo = tracker.track(tracker.prepare(b.rgb, b.depth_m, K_of(b)), key, np.eye(4))
        err = np.linalg.inv(np.linalg.inv(ds[0].T_W_C) @ b.T_W_C) @ odo.T_K_F
        assert odo.ok and np.linalg.norm(err[:3, 3]) < 0.01, (j, err[:3, 3])
        assert float(rotation_angle_deg(err[:3, :3])) < 0.3, j


@pytest.mark.parametrize("coarse", ["Intensity", "PointToPlane"])
def test_a_view_of_one_checkered_wall_keeps_its_guess(coarse: str) -> None:
    """Frames 204 -> 211 of the noisy 3-room apartment (seed 1) see little but one checkered
    wall. From a guess 0.4 mm off the fit must stay within 1 cm: the photometric coarse fit
    does by itself; a point-to-plane one slides 45 cm along the wall (measured), and then
    the hybrid fit from the guess must win over the one from the slid pose."""
    ds = open_dataset("synthetic:apartment?rooms=3&noise=1&seed=1")
    a, b = ds[204], ds[211]
    tracker = Tracker(TrackingConfig(coarse_method=coarse))
    T_A_B = np.linalg.inv(a.T_W_C) @ b.T_W_C
    guess = T_A_B.copy()
    guess[:3, 3] += [0.0004, 0.0, 0.0]
    odo = tracker.fit(tracker.prepare(b.rgb, b.depth_m, K_of(b)),
                      tracker.prepare(a.rgb, a.depth_m, K_of(a)), guess)  # fmt: skip
    err = np.linalg.inv(T_A_B) @ odo.T_K_F
    assert odo.ok and np.linalg.norm(err[:3, 3]) < 0.01, err[:3, 3]


def test_a_low_overlap_fit_from_the_identity_is_checked_against_pnp() -> None:
    """The second frame of the noisy 3-room apartment, from the identity (no velocity yet)
    across a 6 degree turn: the dense fit stops 6.5 degrees wrong at fitness 0.32, within the
    bounds of a good fit (measured with ``sure_fitness=0``: it turned the whole path). Below
    ``sure_fitness`` the PnP start is tried too, and wins."""
    ds = open_dataset("synthetic:apartment?rooms=3&noise=1")
    a, b = ds[0], ds[1]
    tracker = Tracker()
    odo = tracker.track(tracker.prepare(b.rgb, b.depth_m, K_of(b)),
                        tracker.prepare(a.rgb, a.depth_m, K_of(a)), np.eye(4))  # fmt: skip
    err = np.linalg.inv(np.linalg.inv(a.T_W_C) @ b.T_W_C) @ odo.T_K_F
    assert float(rotation_angle_deg(err[:3, :3])) < 0.3, (odo, err)
    assert np.linalg.norm(err[:3, 3]) < 0.01, (odo, err)


def test_the_velocity_guess_scales_with_the_time_since_the_last_tracked_frame() -> None:
    """A step of 5 cm and 4 degrees, continued for 2.5 steps (frames skipped behind the
    rate), is 12.5 cm and 10 degrees about the same axis; 1 step is the step itself."""
    from ngm_frontends.slam import scaled_motion
    from ngm_service.datasets.se3 import so3_exp

    step = np.eye(4)
    step[:3, :3] = so3_exp(np.deg2rad(4.0) * np.array([0.0, 1.0, 0.0]))
    step[:3, 3] = [0.03, 0.0, 0.04]
    np.testing.assert_allclose(scaled_motion(step, 1.0), step, atol=1e-12)
    longer = scaled_motion(step, 2.5)
    assert np.linalg.norm(longer[:3, 3]) == pytest.approx(0.125)
    assert float(rotation_angle_deg(longer[:3, :3])) == pytest.approx(10.0)
    np.testing.assert_allclose(scaled_motion(step, 0.0), np.eye(4), atol=1e-12)
