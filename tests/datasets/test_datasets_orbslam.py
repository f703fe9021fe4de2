"""ORB-SLAM recording player: insertions, pose updates, removals and the acceptance rule."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from ngm_service.datasets import open_dataset
from ngm_service.datasets.events import FrameEvent, GraphUpdateEvent, KeyframeEvent
from ngm_service.datasets.orbslam import OrbSlamRecording


def _vec(x: float, yaw: float = 0.0) -> list[float]:
    return [x, 0.0, 0.0, 0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]


def _write_recording(root) -> None:
    """8 frames; keyframes 0, 3, 5, 6; KF 3 moves at t=5 and is culled at t=6."""
    c2w = {}
    for t in range(8):
        entry = {}
        if t >= 0:
            entry["0"] = _vec(0.0)
        if 3 <= t < 6:
            entry["3"] = _vec(0.3 if t < 5 else 0.25, 0.1 if t >= 5 else 0.0)
        if t >= 5:
            entry["5"] = _vec(0.5)
        if t >= 6:
            entry["6"] = _vec(0.6)
        if t != 7:
            entry["cur"] = _vec(0.1 * t)
        c2w[str(t)] = entry
    text = json.dumps(c2w)
    # A duplicate "cur" key at t=2: the first occurrence must win.
    text = text.replace('"2": {"0": [', '"2": {"cur": [9.0, 0, 0, 0, 0, 0, 1], "0": [', 1)
    (root / "orbslam2_c2w.json").write_text(text)
    pg = {
        "0": [{"KF": 0, "LC": [], "CV": [], "WGT": []}],
        "3": [
            {"KF": 0, "LC": [], "CV": [3], "WGT": [50]},
            {"KF": 3, "LC": [], "CV": [0], "WGT": [50]},
        ],
        # Rejected: frame 4 is not a KF of this snapshot (so KF 2 never appears).
        "4": [{"KF": 0, "LC": [], "CV": [], "WGT": []}, {"KF": 2, "LC": [], "CV": [], "WGT": []}],
        "5": [
            {"KF": 0, "LC": [5], "CV": [3], "WGT": [50]},
            {"KF": 3, "LC": [], "CV": [5], "WGT": [8]},  # weight <= 10: not essential
            {"KF": 5, "LC": [0], "CV": [3], "WGT": [10]},
            {"KF": 9, "LC": [], "CV": [], "WGT": []},  # no pose in c2w at t=5: dropped
        ],
        "6": [
            {"KF": 0, "LC": [6], "CV": [5], "WGT": [11]},
            {"KF": 5, "LC": [], "CV": [], "WGT": []},
            {"KF": 6, "LC": [], "CV": [], "WGT": []},
        ],
    }
    (root / "orbslam2_pg.json").write_text(json.dumps(pg))


def test_player_events_follow_the_reference_semantics(tmp_path) -> None:
    _write_recording(tmp_path)
    rec = OrbSlamRecording(tmp_path)
    assert rec.n_frames == 8
    assert rec.online_poses_W_C[2][0, 3] == 9.0  # first duplicate key wins
    assert np.isnan(rec.online_poses_W_C[7]).all()  # tracking lost
    events = list(rec.timeline(images=None).iter_events(load_frames=False))
    kinds = [
        (type(e).__name__, getattr(e, "frame_index", getattr(e, "keyframe_id", None)))
        for e in events
        if not isinstance(e, GraphUpdateEvent)
    ]
    inserted = [e.keyframe_id for e in events if isinstance(e, KeyframeEvent)]
    assert inserted == [0, 3, 5, 6]  # KF 2 (rejected snapshot) and KF 9 (no pose) never appear
    assert (
        kinds.count(("FrameEvent", 7)) == 1
        and len([e for e in events if isinstance(e, FrameEvent)]) == 8
    )
    updates = {e.seq: e for e in events if isinstance(e, GraphUpdateEvent)}
    assert list(updates) == sorted(updates) and min(updates) == 1
    at5 = next(e for e in updates.values() if 3 in e.poses)
    assert np.isclose(at5.poses[3][0, 3], 0.25) and 0 not in at5.poses  # only changed poses
    assert set(at5.edges) == {(0, 3, "covis"), (0, 5, "loop")}  # CV 3-5 has weight 8
    at6 = next(e for e in updates.values() if e.removed)
    assert at6.removed == [3] and set(at6.edges) == {(0, 5, "covis"), (0, 6, "loop")}
    # Order within a frame: keyframe insertion, graph update, frame pose.
    idx = next(
        i for i, e in enumerate(events) if isinstance(e, KeyframeEvent) and e.keyframe_id == 5
    )
    assert isinstance(events[idx + 1], GraphUpdateEvent) and isinstance(events[idx + 2], FrameEvent)
    assert events[idx + 2].frame_index == 5
    table = rec.timeline().keyframes
    assert table.ids.tolist() == [0, 3, 5, 6]
    assert np.isnan(table.T_W_C_final[1]).all()  # KF 3 was removed
    assert np.isclose(table.T_W_C_final[2][0, 3], 0.5)


def test_orbslam_dataset_serves_images_with_slam_poses(tmp_path) -> None:
    _write_recording(tmp_path)
    synth = open_dataset("synthetic:room?seed=1&frames=8&width=32&height=24")
    (tmp_path / "results").mkdir()
    np.savetxt(tmp_path / "traj.txt", synth.poses_W_C.reshape(-1, 16))
    for i in range(8):
        f = synth[i]
        Image.fromarray(f.rgb).save(tmp_path / "results" / f"frame{i:06d}.jpg")
        Image.fromarray(np.round(f.depth_m * 6553.5).astype(np.uint16)).save(
            tmp_path / "results" / f"depth{i:06d}.png"
        )
    ds = open_dataset(f"orbslam:{tmp_path}")
    assert len(ds) == 8 and ds[4].T_W_C[0, 3] == 0.4 and ds[4].rgb.shape[2] == 3
    kfs = [e for e in ds.timeline() if isinstance(e, KeyframeEvent)]
    assert [e.keyframe_id for e in kfs] == [0, 3, 5, 6]
    assert kfs[1].frame.index == 3 and kfs[1].frame.T_W_C[0, 3] == 0.3  # SLAM pose at insertion
    assert np.allclose(kfs[1].T_W_C_gt, synth.poses_W_C[3])  # traj.txt pose
