"""Value types shared by every reader: pinhole intrinsics and one posed RGB-D frame.

Conventions (DESIGN.md §3): metres; ``T_W_C`` is a 4x4 float64 camera-to-world pose in the
OpenCV camera convention (x right, y down, z forward); ``depth_m`` is z-depth in metres, float32,
0 where missing; ``rgb`` is uint8 ``[H, W, 3]``.

Pixel-centre convention: the pixel with integer index ``(u, v)`` (column, row) has its centre at
the continuous image coordinate ``(u, v)``. Its viewing ray in the camera frame is therefore
``((u - cx) / fx, (v - cy) / fy, 1)``, and a camera point ``p_C`` projects to
``u = fx * x / z + cx``. The image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, pixel centres at integer coordinates (see module doc).

    Attributes:
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels (pixel-centre-at-integer convention).
        cy: Principal point y, pixels.
        width: Image width, pixels.
        height: Image height, pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """The 3x3 float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera resampled to ``width x height`` pixels.

        The image edges stay fixed, so with pixel centres at integers the principal point maps
        as ``cx' = (cx + 0.5) * width / self.width - 0.5`` (no half-pixel shift).

        Args:
            width: New width in pixels.
            height: New height in pixels.

        Returns:
            The scaled intrinsics.
        """
        sx = width / self.width
        sy = height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def to_dict(self) -> dict[str, float | int]:
        """Plain dict ``{fx, fy, cx, cy, width, height}`` (the ``ngm-eval --intrinsics`` format)."""
        return {
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "width": int(self.width),
            "height": int(self.height),
        }

    @staticmethod
    def from_dict(d: dict) -> Intrinsics:
        """Inverse of :meth:`to_dict`; extra keys are ignored."""
        return Intrinsics(
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            width=int(d["width"]),
            height=int(d["height"]),
        )


@dataclass
class Frame:
    """One posed RGB-D frame.

    Attributes:
        index: Frame index in its sequence (0-based, after any stride).
        timestamp_s: Capture time in seconds.
        rgb: Colour, uint8 ``[H, W, 3]``.
        depth_m: Z-depth in metres, float32 ``[H, W]``, 0 where missing.
        intrinsics: Camera intrinsics matching ``rgb`` and ``depth_m``.
        T_W_C: Camera-to-world pose, float64 4x4, OpenCV camera convention.
    """

    index: int
    timestamp_s: float
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    T_W_C: np.ndarray
