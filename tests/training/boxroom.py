"""A box room rendered with the data layer's ray caster (test helper, not a test module)."""

from __future__ import annotations

import math

import numpy as np

from ngm_service.core.types import Intrinsics, Keyframe

ROOM_MIN = np.array([0.0, 0.0, 0.0])
ROOM_MAX = np.array([4.0, 3.0, 2.5])


def room_sdf(p_W: np.ndarray) -> np.ndarray:
    """Exact signed distance to the room's walls, positive inside (free space), metres."""
    inside = np.minimum(p_W - ROOM_MIN, ROOM_MAX - p_W)
    return inside.min(axis=-1)


def _color(p_W: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
    """Smooth colour that varies along every wall (so colour supervision is informative)."""
    c = 0.5 + 0.4 * np.sin(1.7 * p_W + np.array([0.0, 1.0, 2.0]))
    return (255 * c).astype(np.uint8)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV ``T_W_C`` at ``eye`` looking at ``target`` (world z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def intrinsics(width: int = 64, height: int = 48) -> Intrinsics:
    """A small pinhole camera with a ~90 degree horizontal field of view."""
    f = width / 2.0
    return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def render_keyframes(n: int = 6, width: int = 64, height: int = 48) -> list[Keyframe]:
    """``n`` keyframes from the room centre looking around (yaw steps), then at corners."""
    import trimesh

    from ngm_service.datasets.raycast import RayCaster
    from ngm_service.datasets.types import Intrinsics as DsIntrinsics

    box = trimesh.creation.box(extents=ROOM_MAX - ROOM_MIN)
    box.apply_translation((ROOM_MAX + ROOM_MIN) / 2)
    caster = RayCaster(box, color_fn=_color, threads=1)
    k = intrinsics(width, height)
    ds_k = DsIntrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
    centre = (ROOM_MAX + ROOM_MIN) / 2
    out = []
    for i in range(n):
        yaw = 2 * math.pi * i / n
        eye = centre + np.array([0.3 * math.cos(yaw), 0.3 * math.sin(yaw), 0.0])
        target = eye + np.array([math.cos(yaw), math.sin(yaw), -0.15])
        T = look_at(eye, target)
        rgb, depth = caster.render(T, ds_k)
        out.append(Keyframe(i, float(i), rgb, depth.astype(np.float32), k, T))
    return out
