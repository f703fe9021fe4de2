"""Loop closures for ``ngm-slam``: candidates by appearance, verified geometrically.

Every keyframe gets ORB features (OpenCV) at the tracked resolution, each with its 3-D point
in the keyframe's camera from the depth. A new keyframe's candidates are the older keyframes
(``min_gap`` keyframes back or more, so not its own neighbours) whose descriptors match its
own best (brute-force Hamming matching with Lowe's ratio test: a few hundred keyframes of 500
descriptors are searched in milliseconds, no vocabulary to train), plus those its current pose
estimate places near it. A candidate is accepted only when

1. PnP-RANSAC (``cv2.solvePnPRansac``) of the candidate's 3-D points against the new
   keyframe's pixels finds at least ``min_inliers`` inliers, and
2. dense RGB-D odometry (``slam_tracking``) started from that pose converges with fitness at
   least ``min_fitness`` and inlier RMSE at most ``max_rmse_m``, and agrees with PnP to within
   ``max_disagreement_m``.

Two places that look alike (the same furniture in another room) give PnP inliers on the
repeated texture but not a dense fit of the whole image at that pose; requiring both
rejects them (a test injects one).

Frames: ``T_C_N`` maps points of the new keyframe N into candidate keyframe C.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ngm_frontends.slam_tracking import Tracker, TrackFrame


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure settings (see the module docstring)."""

    min_matches: int = 40
    min_gap: int = 10
    candidates: int = 3
    near_m: float = 1.0
    min_inliers: int = 40
    min_fitness: float = 0.3
    """The dense fit's share of pixels with a correspondence: a loop seen again from a few
    tens of cm and 15 degrees away overlaps by 40 % (0.42 measured for the closure of the
    noisy 4-room apartment, 0.14 cm off ground truth; 0.5 rejected it)."""
    max_rmse_m: float = 0.03
    max_disagreement_m: float = 0.1


@dataclass(frozen=True)
class LoopClosure:
    """An accepted (or rejected) candidate: keyframe ids, ``T_C_N`` and its evidence."""

    candidate: int
    new: int
    T_C_N: np.ndarray
    inliers: int
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str = ""


@dataclass
class LoopDetector:
    """Keeps the keyframes' features and finds verified loop closures.

    Args:
        tracker: The front-end's tracker (its dense odometry verifies).
        cfg: Settings.
    """

    tracker: Tracker
    cfg: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        self.frames: dict[int, TrackFrame] = {}

    def add(self, keyframe_id: int, frame: TrackFrame) -> None:
        """Record a keyframe (its ORB features are computed now, in the caller's thread)."""
        self.tracker.features.of(frame)
        self.frames[keyframe_id] = frame

    def candidates(self, new: int, poses_W_C: dict[int, np.ndarray]) -> list[int]:
        """Older keyframes that may show the place of keyframe ``new``: the best appearance
        matches, and those its pose estimate puts within ``near_m``."""
        cfg, tools = self.cfg, self.tracker.features
        f = tools.of(self.frames[new])
        old = [k for k in self.frames if k <= new - cfg.min_gap]
        scored = [(len(tools.match(f, tools.of(self.frames[k]))), k) for k in old]
        by_look = [k for s, k in sorted(scored, reverse=True) if s >= cfg.min_matches]
        p = poses_W_C[new][:3, 3]
        by_place = [k for k in old if np.linalg.norm(poses_W_C[k][:3, 3] - p) < cfg.near_m]
        out: list[int] = []
        for k in by_look[: cfg.candidates] + by_place:
            if k not in out:
                out.append(k)
        return out[: 2 * cfg.candidates]

    def verify(self, candidate: int, new: int) -> LoopClosure:
        """Geometric verification of one candidate (see the module docstring)."""
        cfg, tools = self.cfg, self.tracker.features
        fc, fn = self.frames[candidate], self.frames[new]
        T_C_N_pnp, inliers = tools.pnp(tools.of(fc), tools.of(fn), fn.K)
        if inliers < cfg.min_inliers:
            return LoopClosure(candidate, new, T_C_N_pnp, inliers, 0.0, float("inf"), False,
                               "too few PnP inliers")  # fmt: skip
        odo = self.tracker.fit(fn, fc, T_C_N_pnp)
        gap = float(np.linalg.norm(odo.T_K_F[:3, 3] - T_C_N_pnp[:3, 3]))
        good = odo.fitness >= cfg.min_fitness and odo.rmse_m <= cfg.max_rmse_m
        if not good or gap > cfg.max_disagreement_m:
            why = "dense fit disagrees with PnP" if good else "no dense fit at the PnP pose"
            return LoopClosure(candidate, new, odo.T_K_F, inliers, odo.fitness, odo.rmse_m,
                               False, why)  # fmt: skip
        return LoopClosure(candidate, new, odo.T_K_F, inliers, odo.fitness, odo.rmse_m, True)
