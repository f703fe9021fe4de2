"""``ngm-slam``: map a raw RGB-D recording with poses from its own images.

The front-end reads any dataset of ``ngm_service.datasets`` and never uses its poses (they
only score the result, ``ngm-bench slam``). Each frame is tracked against the current
keyframe (``slam_tracking``: Open3D's RGB-D odometry at 320x240, constant-velocity guess); a
frame becomes a keyframe once the camera moved ``keyframe_trans_m`` or turned
``keyframe_rot_deg`` from the last one, or the overlap (the fit's fitness) fell below
``keyframe_min_fitness``. Keyframes go to the service through ``NgmClient.add_keyframe``
(full resolution) exactly as a third-party front-end would, tracked poses through
``send_frame_pose``.

When a frame cannot be tracked against the keyframe it is tried against the last few
keyframes (relocalisation); a frame that none of them explains is *lost*: not published, not
a keyframe, and counted. After ``max_lost`` lost frames in a row the run stops with
``TrackingLost`` rather than build a wrong map. At a given ``rate_hz`` the frames arrive as
a camera would deliver them: one that is already old when the tracker is free is skipped
(counted), as a camera pipeline drops frames.

Frames of reference: ``T_W_C`` camera to world (the first frame defines the world),
``T_K_C`` camera to its keyframe.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ngm_frontends.slam_graph import Edge
from ngm_frontends.slam_loops import LoopConfig
from ngm_frontends.slam_tracking import Tracker, TrackFrame, TrackingConfig
from ngm_service.datasets.se3 import rotation_angle_deg, so3_exp, so3_log
from ngm_service.datasets.slam_sim import FRONTEND_KEYFRAME_ROT_DEG, FRONTEND_KEYFRAME_TRANS_M


class TrackingLost(RuntimeError):
    """Too many frames in a row could not be tracked; the map would be wrong from here."""


@dataclass(frozen=True)
class SlamConfig:
    """Front-end settings (see the module docstring)."""

    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    loops: LoopConfig | None = field(default_factory=LoopConfig)
    """Loop closure (None: odometry only)."""
    keyframe_trans_m: float = FRONTEND_KEYFRAME_TRANS_M
    keyframe_rot_deg: float = FRONTEND_KEYFRAME_ROT_DEG
    keyframe_min_fitness: float = 0.4
    relocalise_keyframes: int = 3
    max_lost: int = 30


@dataclass
class SlamStats:
    """What the front-end did.

    Attributes:
        frames: Frames of the recording; tracked, skipped (behind the rate) and lost ones.
        keyframes: Keyframes sent; relocalised: frames tracked against an older keyframe.
        wall_s: Duration; track_s: time spent in odometry.
        stamps_s, frame_ids: Timestamp and index of every tracked frame.
        frame_keyframe, T_K_C: The keyframe each tracked frame was tracked against, and its
            pose relative to it (a keyframe's own is the identity).
        keyframe_T_W_C: Pose of every keyframe, as last sent (graph updates change them).
        odometry_T_W_C: Pose of every keyframe from odometry alone (before any closure).
        keyframe_frame: The frame index of every keyframe.
        loops_accepted, loops_rejected, loops_pruned: Verified closures, rejected
            candidates, and accepted closures the graph optimisation then dropped.
        graph_updates: Graph updates sent; skip_edges: edges between keyframes 2-3 apart
            (``slam_closing``).
        send_s, send_blocked_s: The time sending keyframes and graph updates took (beside
            tracking, ``slam_sender``), and the time tracking waited for room in the
            sender's queue.
    """

    frames: int = 0
    tracked: int = 0
    skipped: int = 0
    lost: int = 0
    keyframes: int = 0
    relocalised: int = 0
    wall_s: float = 0.0
    track_s: float = 0.0
    stamps_s: list[float] = field(default_factory=list)
    frame_ids: list[int] = field(default_factory=list)
    frame_keyframe: list[int] = field(default_factory=list)
    T_K_C: list[np.ndarray] = field(default_factory=list)
    keyframe_T_W_C: dict[int, np.ndarray] = field(default_factory=dict)
    odometry_T_W_C: dict[int, np.ndarray] = field(default_factory=dict)
    keyframe_frame: dict[int, int] = field(default_factory=dict)
    loops_accepted: int = 0
    loops_rejected: int = 0
    loops_pruned: int = 0
    graph_updates: int = 0
    skip_edges: int = 0
    send_s: float = 0.0
    send_blocked_s: float = 0.0

    def trajectory_W_C(self, odometry_only: bool = False) -> np.ndarray:
        """float64 ``[N, 4, 4]`` pose of every tracked frame, through its keyframe's pose as
        it is now (after a graph update, the frames move with their keyframes), or as
        odometry alone placed it."""
        kf = self.odometry_T_W_C if odometry_only else self.keyframe_T_W_C
        out = [kf[k] @ T for k, T in zip(self.frame_keyframe, self.T_K_C, strict=True)]
        return np.asarray(out).reshape(-1, 4, 4)

    def summary(self) -> dict[str, Any]:
        """JSON-ready counters."""
        return {
            "frames": self.frames,
            "frames_tracked": self.tracked,
            "frames_skipped": self.skipped,
            "frames_lost": self.lost,
            "keyframes": self.keyframes,
            "relocalised": self.relocalised,
            "loop_closures_accepted": self.loops_accepted,
            "loop_closures_rejected": self.loops_rejected,
            "loop_closures_pruned": self.loops_pruned,
            "graph_updates": self.graph_updates,
            "skip_edges": self.skip_edges,
            "send_s": self.send_s,
            "send_blocked_s": self.send_blocked_s,
            "wall_s": self.wall_s,
            "frontend_fps": (self.tracked + self.lost) / self.track_s if self.track_s else None,
        }


@dataclass
class _Keyframe:
    id: int
    frame: TrackFrame
    T_W_C: np.ndarray


def motion_exceeds(T_K_C: np.ndarray, trans_m: float, rot_deg: float) -> bool:
    """Whether a relative pose moved at least ``trans_m`` or turned ``rot_deg`` (0: off)."""
    moved = trans_m > 0 and float(np.linalg.norm(T_K_C[:3, 3])) >= trans_m
    turned = rot_deg > 0 and float(rotation_angle_deg(T_K_C[:3, :3])) >= rot_deg
    return bool(moved or turned)


class Frontend:
    """Tracks frames and sends keyframes and frame poses (see the module docstring).

    Args:
        send_keyframe: Called with ``(keyframe_id, frame, T_W_C)`` for each new keyframe
            (e.g. ``NgmClient.add_keyframe``).
        send_pose: Called with ``(frame, T_W_C)`` for each tracked frame.
        cfg: Settings.
        send_graph: Called with ``(seq, {keyframe id: T_W_C}, edges)`` after a loop
            closure moved keyframes (e.g. ``NgmClient.update_graph``); edges are
            ``(from, to, kind)``.
    """

    def __init__(
        self,
        send_keyframe: Callable[[int, Any, np.ndarray], None],
        send_pose: Callable[[Any, np.ndarray], None],
        cfg: SlamConfig | None = None,
        send_graph: Callable[[int, dict, list], None] | None = None,
    ):
        from ngm_frontends.slam_closing import LoopCloser

        self.cfg = cfg or SlamConfig()
        self.tracker = Tracker(self.cfg.tracking)
        self.stats = SlamStats()
        self._send_keyframe, self._send_pose, self._send_graph = (
            send_keyframe,
            send_pose,
            send_graph,
        )
        self._keyframes: dict[int, _Keyframe] = {}
        # the last tracked frame: its keyframe, pose there, and the motion of the last step
        self._last: tuple[int, np.ndarray, np.ndarray] | None = None
        # timestamps of the last two tracked frames: the step's duration scales the guess
        self._stamps: tuple[float | None, float | None] = (None, None)
        self._lost_run = 0
        loops = self.cfg.loops
        self.closer = None if loops is None else LoopCloser(loops, self.cfg.tracking)

    def process(self, frame: Any) -> bool:
        """Track one dataset frame (``rgb``, ``depth_m``, ``intrinsics``, ``index``,
        ``timestamp_s``; its ``T_W_C`` is not read); returns whether it was tracked.

        Raises:
            TrackingLost: ``max_lost`` frames in a row were lost.
        """
        k = frame.intrinsics
        K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], np.float64)
        self._apply_closures(self.closer.poll() if self.closer else None)
        t0 = time.perf_counter()
        prepared = self.tracker.prepare(frame.rgb, frame.depth_m, K)
        if not self._keyframes:
            self._track_done(t0)
            self.stats.tracked += 1
            self._new_keyframe(frame, prepared, np.eye(4), None)
            return True
        found = self._locate(prepared, float(frame.timestamp_s))
        self._track_done(t0)
        if found is None:
            self.stats.lost += 1
            self._lost_run += 1
            if self._lost_run >= self.cfg.max_lost:
                raise TrackingLost(
                    f"{self._lost_run} frames in a row could not be tracked (last: frame "
                    f"{frame.index}); stopping rather than building a wrong map"
                )
            return False
        self._lost_run = 0
        self.stats.tracked += 1
        kf, odo = found
        T_W_C = kf.T_W_C @ odo.T_K_F
        prev = self._last_T_W_C() if self._last is not None else T_W_C
        self._last = (kf.id, odo.T_K_F, np.linalg.inv(prev) @ T_W_C)
        self._stamps = (self._stamps[1], float(frame.timestamp_s))
        if kf.id == max(self._keyframes) and not self._needs_keyframe(odo):
            self._record(frame, kf.id, odo.T_K_F)
            self._send_pose(frame, T_W_C)
        else:
            self._new_keyframe(frame, prepared, T_W_C, (kf, odo.T_K_F))
            self._last = (max(self._keyframes), np.eye(4), self._last[2])
        return True

    def finish(self) -> None:
        """Wait for the loop detections still running and apply what they found; stop the
        worker."""
        if self.closer is not None:
            self._apply_closures(self.closer.poll(wait=True))
            self.closer.close()

    def _last_T_W_C(self) -> np.ndarray:
        kid, T_K_C, _ = self._last
        return self._keyframes[kid].T_W_C @ T_K_C

    def _apply_closures(self, poses: dict[int, np.ndarray] | None) -> None:
        """Take the optimised keyframe poses after a closure and send the graph update."""
        s, c = self.stats, self.closer
        if c is not None:
            s.loops_accepted, s.loops_rejected, s.loops_pruned = c.accepted, c.rejected, c.pruned
            s.skip_edges = c.skips
        if not poses:
            return
        moved = {
            k: T for k, T in poses.items()
            if np.abs(T - self._keyframes[k].T_W_C).max() > 1e-4
        }  # fmt: skip
        for k, T in poses.items():
            self._keyframes[k].T_W_C = T
            s.keyframe_T_W_C[k] = T
        if moved and self._send_graph is not None:
            edges = [(e.source, e.target, e.kind) for e in c.graph.edges]
            s.graph_updates += 1
            self._send_graph(s.graph_updates, moved, edges)

    def _track_done(self, t0: float) -> None:
        self.stats.track_s += time.perf_counter() - t0

    def _guess_W(self, stamp_s: float) -> np.ndarray:
        """Constant velocity: the last step's motion, scaled to the time since the last
        tracked frame (a frame skipped behind the rate, or lost, makes the gap 2-3 steps:
        the unscaled step put the guess 10-20 cm and 10 degrees short at 30 Hz)."""
        if self._last is None:
            return np.eye(4)
        step = self._last[2]
        before, last = self._stamps
        if before is not None and last is not None and last > before and stamp_s > last:
            step = scaled_motion(step, (stamp_s - last) / (last - before))
        return self._last_T_W_C() @ step

    def _locate(self, prepared: TrackFrame, stamp_s: float):
        """(keyframe, odometry) of the first keyframe, newest first, that explains the frame
        (``relocalise_keyframes`` of them), or None."""
        guess_W = self._guess_W(stamp_s)
        newest = sorted(self._keyframes, reverse=True)[: 1 + self.cfg.relocalise_keyframes]
        candidates = [self._keyframes[k] for k in newest]
        for n, kf in enumerate(candidates):
            odo = self.tracker.track(prepared, kf.frame, np.linalg.inv(kf.T_W_C) @ guess_W)
            if odo.ok:
                self.stats.relocalised += int(n > 0)
                return kf, odo
        return None

    def _needs_keyframe(self, odo: Any) -> bool:
        c = self.cfg
        return odo.fitness < c.keyframe_min_fitness or motion_exceeds(
            odo.T_K_F, c.keyframe_trans_m, c.keyframe_rot_deg
        )

    def _new_keyframe(self, frame: Any, prepared: TrackFrame, T_W_C: np.ndarray, tracked) -> None:
        """``tracked``: (keyframe, ``T_K_C``) it was tracked against (None: the first)."""
        kid = len(self.stats.keyframe_T_W_C)
        self._send_keyframe(kid, frame, T_W_C)
        self._keyframes[kid] = _Keyframe(kid, prepared, T_W_C)
        s = self.stats
        s.keyframe_T_W_C[kid] = T_W_C
        s.keyframe_frame[kid] = int(frame.index)
        ref = None if tracked is None else tracked[0].id
        s.odometry_T_W_C[kid] = T_W_C if ref is None else s.odometry_T_W_C[ref] @ tracked[1]
        s.keyframes += 1
        if self.closer is not None:
            edge = None
            if tracked is not None:
                info = self.tracker.information(prepared, tracked[0].frame, tracked[1])
                edge = Edge(kid, ref, tracked[1], info)
            self.closer.add_keyframe(kid, prepared, T_W_C, edge)
        self._record(frame, kid, np.eye(4))
        self._send_pose(frame, T_W_C)

    def _record(self, frame: Any, keyframe_id: int, T_K_C: np.ndarray) -> None:
        s = self.stats
        s.stamps_s.append(float(frame.timestamp_s))
        s.frame_ids.append(int(frame.index))
        s.frame_keyframe.append(keyframe_id)
        s.T_K_C.append(np.asarray(T_K_C, np.float64))


def scaled_motion(T: np.ndarray, s: float) -> np.ndarray:
    """The rigid motion ``T`` continued for ``s`` times its duration (rotation angle and
    translation scaled; ``s`` is clipped to 0..4, beyond which a guess is no better)."""
    s = float(np.clip(s, 0.0, 4.0))
    out = np.eye(4)
    out[:3, :3] = so3_exp(so3_log(T[:3, :3]) * s)
    out[:3, 3] = T[:3, 3] * s
    return out


CAMERA_BUFFER_BYTES = 1 << 30
"""Frames ``paced`` loads before a rated run starts (a camera delivers frames ready to use;
rendering a synthetic 640x480 frame takes ~40 ms, beyond the 33 ms between frames at 30 Hz,
and decoding a recording's PNGs 5-15 ms, so a front-end that loads as it goes measures the
loader: beside the service 6 % of the frames were tracked at 30 Hz that way; preloaded,
alone, 94 %)."""


def paced(
    dataset: Any,
    rate_hz: float | None,
    stats: SlamStats,
    buffer_bytes: int = CAMERA_BUFFER_BYTES,
    note: Callable[[str], None] | None = None,
) -> Iterator[Any]:
    """The frames of ``dataset``, as a camera at ``rate_hz`` delivers them: a frame whose
    successor is already due when the consumer asks is skipped (counted in ``stats``).
    Without a rate, every frame in order, each loaded when asked for.

    With a rate, the first frames (up to ``buffer_bytes`` of images) are loaded before the
    clock starts, the rest by a thread of their own meanwhile (as a camera driver would, it
    takes a share of the CPU); ``note`` is told of the loading."""
    n = len(dataset)
    stats.frames = n
    if not rate_hz:
        yield from (dataset[i] for i in range(n))
        return
    frames = _CameraFrames(dataset, buffer_bytes, note)
    t0 = time.perf_counter()
    i = 0
    while i < n:
        due = int((time.perf_counter() - t0) * rate_hz)  # the newest frame delivered by now
        if due > i:
            stats.skipped += min(due, n - 1) - i
            i = min(due, n - 1)
        else:
            time.sleep(max(0.0, (i / rate_hz) - (time.perf_counter() - t0)))
        yield frames.get(i)
        i += 1


class _CameraFrames:
    """Frames by index, ascending: the first ones held in memory, the rest read ahead."""

    def __init__(self, dataset: Any, buffer_bytes: int, note: Callable[[str], None] | None):
        from ngm_frontends.read_ahead import ReadAhead

        n = len(dataset)
        t0 = time.perf_counter()
        first = dataset[0]
        per = max(1, int(np.asarray(first.rgb).nbytes + np.asarray(first.depth_m).nbytes))
        held = int(np.clip(buffer_bytes // per, 1, n))
        if note is not None:
            mib = held * per / 2**20
            note(f"loading {held} of {n} frames before the camera starts ({mib:.0f} MiB)")
        self._held: list[Any] = [first] + [dataset[i] for i in range(1, held)]
        self._rest = iter(ReadAhead((dataset[i] for i in range(held, n)), depth=8).start())
        self._next_rest, self._freed = held, 0
        if note is not None:
            note(f"{held} frames loaded in {time.perf_counter() - t0:.1f} s")

    def get(self, i: int) -> Any:
        """Frame ``i`` (not below one asked for before)."""
        if i < len(self._held):
            frame = self._held[i]
            for j in range(self._freed, i + 1):  # delivered or skipped: its memory goes back
                self._held[j] = None
            self._freed = i + 1
            return frame
        while True:
            frame, self._next_rest = next(self._rest), self._next_rest + 1
            if self._next_rest > i:
                return frame
