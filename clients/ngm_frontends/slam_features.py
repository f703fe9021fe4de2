"""ORB features with depth, matching and PnP-RANSAC (OpenCV) for ``ngm-slam``.

Used twice: as the tracking fallback when dense odometry cannot converge from its guess (a
fast motion; the PnP pose is its new start), and to verify loop-closure candidates
(``slam_loops``). Features are computed once per frame at the tracked resolution and kept
on the ``TrackFrame``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class OrbFeatures:
    """ORB keypoints of a frame with depth: pixels ``[n, 2]``, descriptors uint8 ``[n, 32]``
    and their 3-D points in its camera ``[n, 3]`` (keypoints without depth dropped)."""

    uv: np.ndarray
    descriptors: np.ndarray
    points_C: np.ndarray


class FeatureTools:
    """OpenCV's ORB detector, a Hamming matcher and PnP-RANSAC.

    Args:
        features: ORB features per frame; ratio: Lowe's ratio test.

    Raises:
        ImportError: OpenCV is not installed (``pip install 'neural-graph-map[slam]'``).
    """

    def __init__(self, features: int = 500, ratio: float = 0.8):
        import cv2

        self._cv2 = cv2
        # a low FAST threshold: indoor surfaces (and the synthetic scenes) have little contrast
        self._orb = cv2.ORB_create(nfeatures=features, fastThreshold=7)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.ratio = ratio

    def of(self, frame: Any) -> OrbFeatures:
        """The features of a ``TrackFrame`` (computed on first use, then kept on it)."""
        if frame.features is None:
            frame.features = self._extract(frame.color, frame.depth_m, frame.K)
        return frame.features

    def _extract(self, color: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> OrbFeatures:
        cv2 = self._cv2
        gray = cv2.cvtColor((np.clip(color, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        kps, desc = self._orb.detectAndCompute(gray, None)
        uv = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc
        h, w = depth_m.shape
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
        z = depth_m[vi, ui]
        keep = z > 0
        x = (uv[keep, 0] - K[0, 2]) / K[0, 0] * z[keep]
        y = (uv[keep, 1] - K[1, 2]) / K[1, 1] * z[keep]
        return OrbFeatures(uv[keep], desc[keep], np.stack([x, y, z[keep]], 1))

    def match(self, a: OrbFeatures, b: OrbFeatures) -> np.ndarray:
        """int ``[m, 2]`` (row in a, row in b) of matches passing the ratio test."""
        if len(a.descriptors) < 2 or len(b.descriptors) < 2:
            return np.zeros((0, 2), np.int64)
        knn = self._matcher.knnMatch(a.descriptors, b.descriptors, k=2)
        rows = [
            (m.queryIdx, m.trainIdx)
            for m, n in (p for p in knn if len(p) == 2)
            if m.distance < self.ratio * n.distance
        ]
        return np.asarray(rows, np.int64).reshape(-1, 2)

    def pnp(self, a: OrbFeatures, b: OrbFeatures, K_b: np.ndarray) -> tuple[np.ndarray, int]:
        """``(T_A_B, inliers)``: the pose of frame B in frame A from A's 3-D points seen at
        B's pixels (PnP-RANSAC, 3 px); identity and 0 inliers when it fails."""
        cv2 = self._cv2
        pairs = self.match(a, b)
        if len(pairs) < 6:
            return np.eye(4), 0
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            a.points_C[pairs[:, 0]].astype(np.float64),
            b.uv[pairs[:, 1]].astype(np.float64),
            np.asarray(K_b, np.float64),
            None,
            reprojectionError=3.0,
            iterationsCount=200,
        )
        if not ok or inl is None:
            return np.eye(4), 0
        T_B_A = np.eye(4)
        T_B_A[:3, :3], T_B_A[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        return np.linalg.inv(T_B_A), len(inl)
