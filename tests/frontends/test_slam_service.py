"""``ngm-slam`` against a real service, and loop verification on true and false candidates."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("open3d")
pytest.importorskip("cv2")

from ngm_client import NgmClient
from ngm_frontends.slam_cli import main
from ngm_frontends.slam_loops import LoopDetector
from ngm_frontends.slam_tracking import Tracker
from ngm_service.datasets import open_dataset
from ngm_service.eval.trajectory import ate, read_tum

SPEC = "synthetic:room?frames=60&laps=1.5&width=320&height=240"


def test_slam_cli_maps_a_recording_and_sends_its_loop_closure(
    make_service, zrouter: str, tmp_path, capsys
) -> None:
    """Keyframes, frame poses and the graph update of the closure on the second lap reach
    the service; the trajectory file holds every tracked frame, close to ground truth."""
    make_service(engine={"mode": "lockstep"})
    traj = tmp_path / "traj.txt"
    rc = main([SPEC, "--connect", zrouter, "--trajectory-out", str(traj), "--no-progress"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    with NgmClient.connect(zrouter, timeout_s=60.0) as ngm:
        status = ngm.status()
    assert status.keyframes == out["keyframes"] > 3
    assert out["loop_closures_accepted"] >= 1 and out["graph_updates"] >= 1
    assert status.last_graph_seq == out["graph_updates"]
    stamps, T = read_tum(traj)
    ds = open_dataset(SPEC)
    assert len(stamps) == out["frames_tracked"] >= 0.95 * len(ds)
    assert out["frames_tracked"] + out["frames_lost"] == out["frames"] == len(ds)
    idx = np.searchsorted(ds.timestamps_s, stamps - 1e-6)  # the TUM stamps are the frames'
    np.testing.assert_allclose(ds.timestamps_s[idx], stamps, atol=1e-5)
    assert ate(T, ds.poses_W_C[idx]).rmse_m < 0.02


def _keyframe(tracker: Tracker, frame):
    k = frame.intrinsics
    K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1.0]])
    return tracker.prepare(frame.rgb, frame.depth_m, K)


def test_a_true_loop_candidate_is_accepted_and_a_look_alike_rejected() -> None:
    """The same place on the second lap (a few cm apart) is accepted with the right relative
    pose; the same view of another room of the same generator, and a view of the same room
    from elsewhere, are rejected."""
    room = open_dataset("synthetic:room?frames=60&laps=2&width=320&height=240&noise=1")
    other = open_dataset("synthetic:room?seed=3&frames=60&width=320&height=240&noise=1")
    tracker = Tracker()
    det = LoopDetector(tracker)
    views = {0: room[5], 1: room[25], 2: other[5], 20: room[66]}
    for kid, frame in views.items():
        det.add(kid, _keyframe(tracker, frame))
    true = det.verify(0, 20)
    assert true.accepted, true
    T_gt = np.linalg.inv(views[0].T_W_C) @ views[20].T_W_C
    assert np.linalg.norm(true.T_C_N[:3, 3] - T_gt[:3, 3]) < 0.02
    for wrong in (1, 2):
        r = det.verify(wrong, 20)
        assert not r.accepted, (wrong, r)
    assert 0 in det.candidates(20, {k: v.T_W_C for k, v in views.items()})
