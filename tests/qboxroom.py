"""Box room keyframes ray-cast with the data layer's RayCaster (test helper for queries)."""

from __future__ import annotations

import math

import numpy as np

from ngm_service.core.types import Intrinsics, Keyframe

ROOM_MIN = np.array([0.0, 0.0, 0.0])
ROOM_MAX = np.array([3.0, 2.4, 2.0])


def room_sdf(p_W: np.ndarray) -> np.ndarray:
    """Exact distance to the nearest wall, positive inside the room (free space), metres."""
    return np.minimum(p_W - ROOM_MIN, ROOM_MAX - p_W).min(axis=-1)


def wall_color(p_W: np.ndarray) -> np.ndarray:
    """The walls' colour function at points, float ``[N, 3]`` in 0..255 (rendered as uint8)."""
    return 255 * (0.5 + 0.4 * np.sin(1.7 * p_W + np.array([0.0, 1.0, 2.0])))


def points_on_walls(n: int, inset_m: float, seed: int) -> np.ndarray:
    """``n`` random points ``inset_m`` inside the room from a random wall, float64 ``[n, 3]``."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(ROOM_MIN, ROOM_MAX, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 1, ROOM_MAX[axis] - inset_m, ROOM_MIN[axis] + inset_m)
    return p


def _color(p_W: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
    return wall_color(p_W).astype(np.uint8)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world pose at ``eye`` looking at ``target`` (world z up)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def camera(width: int = 64, height: int = 48) -> Intrinsics:
    """Pinhole camera with a ~90 degree horizontal field of view."""
    f = width / 2.0
    return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def caster():
    """RayCaster of the room's inward-facing box."""
    import trimesh

    from ngm_service.datasets.raycast import RayCaster

    box = trimesh.creation.box(extents=ROOM_MAX - ROOM_MIN)
    box.apply_translation((ROOM_MAX + ROOM_MIN) / 2)
    return RayCaster(box, color_fn=_color, threads=1)


def poses(n: int) -> list[np.ndarray]:
    """Cameras near the centre looking around the room, alternately up and down."""
    centre = (ROOM_MAX + ROOM_MIN) / 2
    out = []
    for i in range(n):
        yaw = 2 * math.pi * i / n
        eye = centre + np.array([0.4 * math.cos(yaw), 0.3 * math.sin(yaw), 0.0])
        pitch = -0.5 if i % 2 else 0.4
        out.append(look_at(eye, eye + np.array([math.cos(yaw), math.sin(yaw), pitch])))
    return out


def render_keyframes(n: int = 8, width: int = 64, height: int = 48) -> list[Keyframe]:
    """``n`` keyframes of the room."""
    from ngm_service.datasets.types import Intrinsics as DsIntrinsics

    rc = caster()
    k = camera(width, height)
    ds_k = DsIntrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
    frames = []
    for i, T in enumerate(poses(n)):
        rgb, depth = rc.render(T, ds_k)
        frames.append(Keyframe(i, float(i), rgb, depth.astype(np.float32), k, T))
    return frames
