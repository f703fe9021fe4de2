"""Axis-aligned mesh primitives for synthetic scenes: quads, boxes, walls with door openings.

Every quad is emitted as two triangles whose normal ``du x dv`` points to the visible side, and
remembers a material index and the world axis of its normal (used by ``texture.shade``).
"""

from __future__ import annotations

import numpy as np

_UNIT = np.eye(3)


class MeshBuilder:
    """Accumulates triangles with a material and a normal axis per face."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._mats: list[int] = []
        self._axes: list[int] = []

    @property
    def n_faces(self) -> int:
        """Number of triangles so far."""
        return 2 * len(self._verts)

    def quad(self, p0, du, dv, material: int) -> None:
        """Add the parallelogram ``p0 + a du + b dv`` (a, b in [0, 1]); normal along du x dv."""
        p0, du, dv = (np.asarray(x, dtype=np.float64) for x in (p0, du, dv))
        if np.linalg.norm(du) < 1e-9 or np.linalg.norm(dv) < 1e-9:
            return
        n = np.cross(du, dv)
        self._verts.append(np.array([p0, p0 + du, p0 + du + dv, p0 + dv]))
        self._mats.append(int(material))
        self._axes.append(int(np.argmax(np.abs(n))))

    def rect(self, axis: int, value: float, lo, hi, facing: int, material: int) -> None:
        """Axis-aligned rectangle in the plane ``x[axis] = value``.

        Args:
            axis: Normal axis (0, 1, 2).
            value: Plane coordinate.
            lo: Lower corner in the two other axes (in increasing axis order).
            hi: Upper corner in the two other axes.
            facing: +1 or -1, the normal direction along ``axis``.
            material: Material index.
        """
        a, b = [k for k in range(3) if k != axis]
        if hi[0] - lo[0] <= 1e-9 or hi[1] - lo[1] <= 1e-9:
            return
        p0 = np.zeros(3)
        p0[axis], p0[a], p0[b] = value, lo[0], lo[1]
        du = _UNIT[a] * (hi[0] - lo[0])
        dv = _UNIT[b] * (hi[1] - lo[1])
        if np.sign(np.cross(du, dv)[axis]) != facing:
            du, dv = dv, du
        self.quad(p0, du, dv, material)

    def box(self, lo, hi, material: int, skip_bottom: bool = False) -> None:
        """Closed axis-aligned box with outward normals (optionally without its bottom face)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        for axis in range(3):
            a, b = [k for k in range(3) if k != axis]
            r_lo, r_hi = (lo[a], lo[b]), (hi[a], hi[b])
            if not (skip_bottom and axis == 2):
                self.rect(axis, lo[axis], r_lo, r_hi, -1, material)
            self.rect(axis, hi[axis], r_lo, r_hi, +1, material)

    def wall(
        self, axis: int, value: float, span, height: float, facing: int, material: int, doors=()
    ) -> None:
        """A vertical wall in the plane ``x[axis] = value`` (axis 0 or 1) with door holes.

        Args:
            axis: 0 (wall of constant x) or 1 (constant y).
            value: Plane coordinate.
            span: ``(s0, s1)`` extent along the other horizontal axis.
            height: Wall height (z from 0).
            facing: Normal direction (+1 / -1) along ``axis``.
            material: Material index.
            doors: ``(d0, d1, door_height)`` openings along the span, floor to door height.
        """
        s0, s1 = span
        cuts = sorted((max(s0, d0), min(s1, d1), hd) for d0, d1, hd in doors)
        pos = s0
        for d0, d1, hd in cuts:
            self._wall_piece(axis, value, (pos, d0), (0.0, height), facing, material)
            self._wall_piece(axis, value, (d0, d1), (hd, height), facing, material)
            pos = d1
        self._wall_piece(axis, value, (pos, s1), (0.0, height), facing, material)

    def _wall_piece(self, axis, value, s, z, facing, material):
        if axis == 0:  # plane x = value; other axes (y, z)
            self.rect(0, value, (s[0], z[0]), (s[1], z[1]), facing, material)
        else:  # plane y = value; other axes (x, z)
            self.rect(1, value, (s[0], z[0]), (s[1], z[1]), facing, material)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(vertices [4Q, 3], faces [2Q, 3], face_material [2Q], face_axis [2Q])``."""
        if not self._verts:
            raise ValueError("empty mesh")
        v = np.concatenate(self._verts, axis=0)
        q = np.arange(len(self._verts))[:, None] * 4
        tri = np.array([[0, 1, 2], [0, 2, 3]])
        faces = (q[:, :, None] + tri[None]).reshape(-1, 3)
        mats = np.repeat(np.asarray(self._mats), 2)
        axes = np.repeat(np.asarray(self._axes), 2)
        return v, faces.astype(np.int64), mats, axes
