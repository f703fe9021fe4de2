"""Poses from real systems: rotations off orthonormal by 4e-4 replay through a real service.

A Kinect sequence replayed with its poses as shipped used to fail at its first keyframes
(``rotation not orthonormal (error 0.00105 > 1e-3)``). The service now accepts rotations within
``ROTATION_TOL`` (1e-2), stores them re-orthonormalised, and refuses worse ones with
``INVALID_REQUEST`` naming the field, the measured error and the tolerance.
"""

from __future__ import annotations

import logging
import time

import msgpack
import numpy as np
import pytest

from ngm_client import NgmClient, NgmInvalidRequest
from ngm_client import _transport as zt  # to send what the client itself would refuse
from ngm_frontends.replay import replay_timeline
from ngm_schemas import (
    ENCODING,
    ROTATION_TOL,
    GraphUpdateMsg,
    KeyframeMsg,
    encode,
    rotation_error,
)
from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam

SPEC = "synthetic:room?frames=30&width=64&height=48"
LOOSE = 4e-4
"""Orthonormality error of the rotations of a real Kinect sequence as shipped."""

SETTINGS = {"engine": {"mode": "lockstep"}, "training": {"iterations_per_frame": 0}}


def _loosen(T: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """``T`` with rotation ``R (I + E)``: a random general (not skew) ``E`` scaled so that the
    orthonormality error, measured as the service does, is ``eps`` (to first order)."""
    E = rng.uniform(-1.0, 1.0, (3, 3))
    E *= eps / np.abs(E + E.T).max()  # (I + E)ᵀ(I + E) − I = E + Eᵀ + O(eps²)
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = out[:3, :3] @ (np.eye(3) + E)
    return out


class _AsShipped:
    """A dataset whose ground-truth rotations are off orthonormal by ``eps``, as real files are."""

    def __init__(self, ds, eps: float, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.ds = ds
        self.name, self.is_loop = ds.name, ds.is_loop
        self.poses_W_C = np.array([_loosen(T, eps, rng) for T in ds.poses_W_C])

    timestamps_s = property(lambda self: self.ds.timestamps_s)
    intrinsics = property(lambda self: self.ds.intrinsics)
    gt_mesh_path = property(lambda self: self.ds.gt_mesh_path)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int):
        return self.ds[i]


def _stored_poses(svc, ids) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The service's keyframe-store and anchor poses (read while the worker cannot write)."""
    worker = svc.engine._worker
    with worker.map_lock.write():
        mapper = worker.mapper
        store = {int(k): mapper.store.pose(int(k)) for k in ids}
        anchors = {int(k): mapper.anchors.keyframe_pose(int(k)) for k in ids}
    return store, anchors


def test_pose_tolerance_replay_of_poses_as_shipped(make_service, zrouter: str) -> None:
    svc = make_service(**SETTINGS)
    ds = _AsShipped(open_dataset(SPEC), LOOSE)
    errs = [rotation_error(T) for T in ds.poses_W_C]
    assert min(errs) > LOOSE * 0.95 and max(errs) < LOOSE * 1.05
    # Drift 0: the odometry composition alone once grew the file's 4e-4 past the old 1e-3.
    cfg = SlamSimConfig(keyframe_every=3, drift_trans_m_per_m=0.0, drift_yaw_deg_per_m=0.0)
    timeline = simulate_slam(ds, cfg)
    kf = timeline.keyframes
    (upd,) = timeline.graph_updates  # the room is a loop: ground-truth correction at its end
    # What goes out carries the file's error where the simulator passes poses through.
    assert rotation_error(kf.T_W_C_inserted[0]) > LOOSE * 0.95
    assert min(rotation_error(T) for T in upd.poses.values()) > LOOSE * 0.95

    with NgmClient.connect(zrouter, timeout_s=60.0) as ngm:
        ngm.wait_until_ready(30.0)
        stats = replay_timeline(ngm, timeline, progress=False)
        status = ngm.status()

    assert stats.keyframes == status.keyframes == len(kf.ids) == 11
    assert stats.duplicates == 0
    assert stats.graph_updates == 1 and status.last_graph_seq == upd.seq
    assert stats.frames == 30
    store, anchors = _stored_poses(svc, kf.ids)
    for k, sent in zip(kf.ids, kf.T_W_C_final, strict=True):
        for T in (store[int(k)], anchors[int(k)]):
            assert rotation_error(T) < 1e-6
            assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)
            np.testing.assert_allclose(T[:3, 3], sent[:3, 3], atol=1e-9)  # translation kept
            np.testing.assert_allclose(T[:3, :3], sent[:3, :3], atol=2 * LOOSE)
            np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def _with_pose(msg, T: np.ndarray, *path: str | int) -> bytes:
    """``msg`` encoded, then its pose at ``path`` replaced by ``T`` (no client-side check)."""
    obj = msgpack.unpackb(encode(msg), raw=False)
    node = obj
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = np.asarray(T).tolist()
    return msgpack.packb(obj, use_bin_type=True)


def test_pose_tolerance_refuses_rotations_beyond_it(
    make_service, zrouter: str, frames, caplog: pytest.LogCaptureFixture
) -> None:
    svc = make_service(**SETTINGS)
    rng = np.random.default_rng(1)
    f = frames[0]
    bad = _loosen(f.T_W_C, 2e-2, rng)
    measured = f"error {rotation_error(bad):.3g} > tolerance 1e-2"
    assert rotation_error(bad) > ROTATION_TOL
    K = {k: getattr(f.intrinsics, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
    good_kf = KeyframeMsg(
        keyframe_id=0, timestamp_s=0.0, T_W_C=f.T_W_C, rgb=f.rgb, depth=f.depth_m, intrinsics=K
    )

    with NgmClient.connect(zrouter, timeout_s=30.0) as ngm:
        ngm.wait_until_ready(30.0)
        keys = ngm.keys

        # The client refuses before sending ...
        with pytest.raises(NgmInvalidRequest) as info:
            ngm.add_keyframe(0, f.rgb, f.depth_m, K, bad)
        expected = f"T_W_C: rotation of keyframe 0 not orthonormal ({measured})"
        assert str(info.value) == f"invalid request: {expected}"
        # ... and so does the service, for a client that does not validate.
        payload = _with_pose(good_kf, bad, "T_W_C")
        with pytest.raises(NgmInvalidRequest) as info:
            zt.request(
                ngm.session, keys.keyframe, payload, timeout_s=30.0, priority=zt.PRIORITY_INGEST
            )
        message = str(info.value)
        assert "INVALID_REQUEST" in message and "T_W_C" in message and measured in message

        assert not ngm.add_keyframe(0, f.rgb, f.depth_m, K, f.T_W_C).duplicate  # nothing stored
        assert ngm.status().keyframes == 1

        # Graph update poses: the same, naming the keyframe.
        with pytest.raises(NgmInvalidRequest) as info:
            ngm.update_graph(1, {0: bad})
        assert f"poses.0.T_W_C: rotation of keyframe 0 not orthonormal ({measured})" in str(
            info.value
        )
        good_upd = GraphUpdateMsg(seq=1, poses=[{"keyframe_id": 0, "T_W_C": f.T_W_C}])
        payload = _with_pose(good_upd, bad, "poses", 0, "T_W_C")
        with pytest.raises(NgmInvalidRequest) as info:
            zt.request(
                ngm.session, keys.graph, payload, timeout_s=30.0, priority=zt.PRIORITY_INGEST
            )
        message = str(info.value)
        assert "poses.0.T_W_C" in message and "keyframe 0" in message and measured in message

        # Frame poses are best effort: a bad one is dropped with a log line, nothing breaks.
        frame = {"schema_version": 1, "frame_index": 5, "timestamp_s": 0.0, "T_W_C": bad.tolist()}
        with caplog.at_level(logging.WARNING, logger="ngm_service.transport.server"):
            ngm.session.put(keys.frame, msgpack.packb(frame), encoding=ENCODING)
            deadline = time.monotonic() + 10.0
            while "frame pose dropped (invalid)" not in caplog.text:
                assert time.monotonic() < deadline, "no log line for the dropped frame pose"
                time.sleep(0.05)
        assert measured in caplog.text
        (rx_frame,) = [t for t in svc.server._threads if t.name == "ngm-rx-frame"]
        assert rx_frame.is_alive()
        ngm.send_frame_pose(_loosen(f.T_W_C, LOOSE, rng), frame_index=6)

        # The seq stayed free; a loose update (5e-3: beyond the old 1e-3, within the tolerance)
        # is applied re-orthonormalised.
        loose = _loosen(f.T_W_C, 5e-3, rng)
        assert not ngm.update_graph(1, {0: loose}).duplicate
        status = ngm.status()
    assert status.keyframes == 1 and status.last_graph_seq == 1
    store, anchors = _stored_poses(svc, [0])
    for T in (store[0], anchors[0]):
        assert rotation_error(T) < 1e-6
        np.testing.assert_allclose(T[:3, 3], loose[:3, 3], atol=1e-9)
