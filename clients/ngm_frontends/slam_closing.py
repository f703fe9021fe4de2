"""Loop closing beside tracking: detection in a worker thread, the graph optimised on a hit.

Each new keyframe is handed to one worker thread (``slam_loops.LoopDetector``: ORB features,
candidates, PnP + dense verification, with its own tracker), so tracking keeps the sensor
rate while a closure is verified; there, too, the new keyframe is fitted to the keyframes 2
and 3 before it, and each sure fit becomes a *skip edge* (covisibility) of the graph: a second
measurement of each stretch of the path. The tracking thread collects finished detections at its
next frame (:meth:`LoopCloser.poll`): an accepted closure becomes an uncertain loop edge, the
graph is optimised (``slam_graph``) and the new keyframe poses come back for the front-end to
apply and to send as one graph update.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from ngm_frontends.slam_graph import Edge, KeyframeGraph
from ngm_frontends.slam_loops import LoopClosure, LoopConfig, LoopDetector
from ngm_frontends.slam_tracking import (
    Tracker,
    TrackFrame,
    TrackingConfig,
    limit_openmp_threads,
)


class LoopCloser:
    """Loop detection in a worker thread and the keyframe graph (see the module docstring).

    Args:
        cfg: Loop-closure settings; tracking: settings of the verifying tracker.
    """

    def __init__(
        self, cfg: LoopConfig, tracking: TrackingConfig, skip_back: tuple[int, ...] = (2, 3)
    ):
        self.detector = LoopDetector(Tracker(tracking), cfg)
        self.graph = KeyframeGraph()
        self.closures: list[LoopClosure] = []
        self.pruned = 0
        self.skips = 0  # skip edges added (``_skip_edges``)
        self.skip_back = skip_back
        self._pool = ThreadPoolExecutor(  # its fits run there
            1, "ngm-slam-loops", initializer=limit_openmp_threads, initargs=(tracking.threads,)
        )
        self._pending: list[Future] = []

    @property
    def accepted(self) -> int:
        return sum(c.accepted for c in self.closures)

    @property
    def rejected(self) -> int:
        return sum(not c.accepted for c in self.closures)

    def add_keyframe(
        self, keyframe_id: int, frame: TrackFrame, T_W_C: np.ndarray, edge: Edge | None
    ) -> None:
        """A new keyframe, the odometry edge that placed it, and a detection for it."""
        self.graph.poses_W_C[keyframe_id] = np.asarray(T_W_C, np.float64)
        if edge is not None:
            self.graph.edges.append(edge)
        poses = dict(self.graph.poses_W_C)
        self._pending.append(self._pool.submit(self._detect, keyframe_id, frame, poses))

    def _detect(
        self, keyframe_id: int, frame: TrackFrame, poses: dict
    ) -> tuple[list[LoopClosure], list[Edge]]:
        d = self.detector
        d.add(keyframe_id, frame)
        out = []
        for c in d.candidates(keyframe_id, poses):
            r = d.verify(c, keyframe_id)
            out.append(r)
            if r.accepted:
                break
        return out, self._skip_edges(keyframe_id, frame, poses)

    def _skip_edges(self, new: int, frame: TrackFrame, poses: dict) -> list[Edge]:
        """Edges from the new keyframe to the keyframes ``skip_back`` before it, where a
        dense fit from the current estimate is sure: a second measurement of each stretch of
        the path, so that the optimisation after a closure can tell an odometry edge that
        was off (one early rotation error of 0.5-0.7 degrees was spread over the whole loop)
        from the rest."""
        d, out = self.detector, []
        for back in self.skip_back:
            old = new - back
            if old not in d.frames or old not in poses:
                continue
            start = np.linalg.inv(poses[old]) @ poses[new]
            odo = d.tracker.fit(frame, d.frames[old], start)
            if d.tracker.sure(odo, start):
                info = d.tracker.information(frame, d.frames[old], odo.T_K_F)
                out.append(Edge(new, old, odo.T_K_F, info, skip=True))
        return out

    def poll(self, wait: bool = False) -> dict[int, np.ndarray] | None:
        """Collect finished detections (all of them with ``wait``); after an accepted
        closure, the optimised keyframe poses (else None)."""
        done = [f for f in self._pending if wait or f.done()]
        self._pending = [f for f in self._pending if f not in done]
        hit = False
        for f in done:
            closures, skips = f.result()
            self.graph.edges.extend(skips)
            self.skips += len(skips)
            for c in closures:
                self.closures.append(c)
                if c.accepted:
                    self.graph.edges.append(self._loop_edge(c))
                    hit = True
        if not hit:
            return None
        poses, pruned = self.graph.optimise()
        self.pruned += pruned
        self.graph.poses_W_C.update(poses)
        return poses

    def _loop_edge(self, c: LoopClosure) -> Edge:
        d = self.detector
        info = d.tracker.information(d.frames[c.new], d.frames[c.candidate], c.T_C_N)
        return Edge(c.new, c.candidate, c.T_C_N, info, loop=True)

    def close(self) -> None:
        """Stop the worker (pending detections are dropped)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
