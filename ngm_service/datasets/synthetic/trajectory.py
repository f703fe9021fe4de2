"""Smooth closed camera paths through synthetic floor plans.

* Room scan: an ellipse around the room centre, camera looking 40 deg outward from the
  direction of travel (across the room towards the walls and corners), with a yaw sweep of
  +-35 deg.
* Apartment loop: a periodic cubic spline through every room (an arc between its two doors,
  pulled towards the room centre) and, perpendicularly, through every door of the ring; the
  camera looks along the path with a +-20 deg yaw sweep that fades near doors.

Both are sampled at equal arc length, so consecutive frames overlap evenly; the last frame is one
step before the first, which makes the trajectory a loop that returns to its start. Poses are
OpenCV camera-to-world, z up, camera height about 1.4 m, pitched down about 8 deg.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ngm_service.datasets.se3 import look_at_W_C
from ngm_service.datasets.synthetic.layout import Layout


@dataclass(frozen=True)
class ClosedPath:
    """A closed horizontal path and how the camera looks while following it.

    Attributes:
        xy: ``[M, 2]`` dense samples (periodic, without the duplicate end point).
        look: ``"along"`` (tangent) or ``"outward"`` (tangent turned ``outward_deg`` away from
            ``center``).
        center: Centre for ``"outward"``.
        yaw_amp_deg: Amplitude of the yaw sweep.
        yaw_periods: Sweeps per loop (integer, so that the loop closes).
        height_m: Mean camera height.
        pitch_deg: Mean pitch (negative looks down).
        doors_xy: Door centres; the yaw sweep fades within 1.5 m of them.
        outward_deg: Outward turn for ``look="outward"``.
        look_ahead_m: The heading follows the chord from ``s - d`` to ``s + d`` of the path,
            which spreads turns over about ``2 d`` metres.
    """

    xy: np.ndarray
    look: str
    center: np.ndarray
    yaw_amp_deg: float
    yaw_periods: int
    height_m: float
    pitch_deg: float
    doors_xy: np.ndarray
    outward_deg: float = 40.0
    look_ahead_m: float = 0.8

    @property
    def length_m(self) -> float:
        """Length of the closed path."""
        d = np.diff(np.vstack([self.xy, self.xy[:1]]), axis=0)
        return float(np.linalg.norm(d, axis=1).sum())

    def poses(self, n_frames: int, laps: float = 1.0) -> np.ndarray:
        """``[round(n_frames * laps), 4, 4]`` camera-to-world poses at equal arc-length steps
        of ``length / n_frames`` (a later lap repeats the first lap's poses)."""
        closed = np.vstack([self.xy, self.xy[:1]])
        seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        L = cum[-1]
        s = (np.arange(round(n_frames * laps)) * (L / n_frames)) % L
        n_frames = len(s)
        p = np.stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])], 1)
        ds = min(self.look_ahead_m, L / 8)  # heading from a chord: smooth turns
        ahead = np.stack(
            [
                np.interp((s + ds) % L, cum, closed[:, 0]),
                np.interp((s + ds) % L, cum, closed[:, 1]),
            ],
            1,
        )
        behind = np.stack(
            [
                np.interp((s - ds) % L, cum, closed[:, 0]),
                np.interp((s - ds) % L, cum, closed[:, 1]),
            ],
            1,
        )
        tangent = ahead - behind
        heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        if self.look == "outward":  # between the tangent and the outward normal
            out = np.arctan2(p[:, 1] - self.center[1], p[:, 0] - self.center[0])
            heading = heading + np.radians(self.outward_deg) * np.sign(np.sin(out - heading))
        phase = 2 * np.pi * s / L
        amp = np.full(n_frames, np.radians(self.yaw_amp_deg))
        if len(self.doors_xy):
            d = np.min(np.linalg.norm(p[:, None] - self.doors_xy[None], axis=2), axis=1)
            amp *= np.clip(d / 1.5, 0.15, 1.0)
        yaw = heading + amp * np.sin(self.yaw_periods * phase)
        pitch = np.radians(self.pitch_deg + 4.0 * np.sin(3 * phase + 1.0))
        z = self.height_m + 0.05 * np.sin(5 * phase)
        poses = np.empty((n_frames, 4, 4))
        for k in range(n_frames):
            eye = np.array([p[k, 0], p[k, 1], z[k]])
            fwd = np.array(
                [
                    np.cos(pitch[k]) * np.cos(yaw[k]),
                    np.cos(pitch[k]) * np.sin(yaw[k]),
                    np.sin(pitch[k]),
                ]
            )
            poses[k] = look_at_W_C(eye, eye + fwd)
        return poses


def room_scan_path(layout: Layout, rng: np.random.Generator) -> ClosedPath:
    """An outward-looking ellipse inside the (single) room."""
    room = layout.rooms[0]
    c = room.center + rng.uniform(-0.2, 0.2, 2)
    rx, ry = 0.25 * room.size
    start = rng.uniform(0, 2 * np.pi)
    th = start + np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    xy = np.stack([c[0] + rx * np.cos(th), c[1] + ry * np.sin(th)], 1)
    return ClosedPath(
        xy, "outward", c, 35.0, 4, float(rng.uniform(1.3, 1.5)), -12.0, np.zeros((0, 2))
    )


def apartment_loop_path(layout: Layout, rng: np.random.Generator) -> ClosedPath:
    """A smooth loop through every room of the ring and straight through each door."""
    from scipy.interpolate import CubicSpline

    pts = []
    n = len(layout.ring)
    for k, (room_idx, door_idx) in enumerate(layout.ring):
        room = layout.rooms[room_idx]
        door_in = layout.doors[layout.ring[k - 1][1]].center
        door_out = layout.doors[door_idx].center
        # Between the two doors, pulled half way towards the room centre: an arc through the
        # room rather than a hairpin to its centre and back.
        mid = 0.5 * (door_in + door_out)
        jitter = rng.uniform(-0.25, 0.25, 2) * room.size / 4
        pts.append(0.5 * mid + 0.5 * room.center + jitter)
        door = layout.doors[door_idx]
        nxt = layout.rooms[layout.ring[(k + 1) % n][0]]
        direction = np.sign((nxt.center - room.center) @ door.normal) * door.normal
        for off in (-0.8, 0.0, 0.8):
            pts.append(door.center + off * direction)
    pts = np.array(pts)
    closed = np.vstack([pts, pts[:1]])
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    spline = CubicSpline(chord, closed, bc_type="periodic")
    xy = spline(np.linspace(0, chord[-1], 4000, endpoint=False))
    doors_xy = np.array([d.center for d in layout.doors])
    return ClosedPath(
        xy, "along", np.zeros(2), 25.0, 9, float(rng.uniform(1.3, 1.5)), -8.0, doors_xy
    )
