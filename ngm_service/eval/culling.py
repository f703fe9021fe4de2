"""Mesh culling of the paper's evaluation protocol (digest §15.2, Co-SLAM style).

1. The mesh is subdivided so that no edge exceeds ``max_edge_m`` (0.1 m).
2. Bounds: faces with no vertex inside the scene bounds grown by ``bounds_margin_m`` (2 cm) are
   dropped. The bounds are the AABB of the points seen by the GT depth maps at the GT poses
   (:func:`scene_bounds`), or the GT mesh's AABB when there is no trajectory.
3. Frustum and occlusion, over every ``pose_stride``-th (2nd) GT pose at half the camera
   resolution (``Intrinsics.scaled``, edges fixed, so without the reference's half-pixel shift):
   a vertex is in the frustum when ``z > 0`` and it projects inside ``[0, W-1] x [0, H-1]``;
   it is observed when also ``z < D + tol_m`` (3 cm), where ``D`` is the depth of the mesh
   being culled (self-occlusion, as Co-SLAM's script), ray cast (double sided, Embree) from that
   pose and read at the nearest pixel. Faces are kept when any vertex was ever in a frustum and
   any vertex was ever observed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ngm_service.datasets.types import Intrinsics


@dataclass(frozen=True)
class CullSettings:
    """Culling parameters (defaults = the paper's protocol).

    Attributes:
        pose_stride: Use every n-th pose.
        resolution_scale: Camera resolution factor (0.5 = half resolution).
        tol_m: Occlusion tolerance.
        max_edge_m: Subdivision edge length before culling.
        bounds_margin_m: Margin around the scene bounds.
    """

    pose_stride: int = 2
    resolution_scale: float = 0.5
    tol_m: float = 0.03
    max_edge_m: float = 0.1
    bounds_margin_m: float = 0.02


def subdivide(mesh, max_edge_m: float):
    """``mesh`` subdivided so that every edge is at most ``max_edge_m`` (geometry only)."""
    import trimesh

    v, f = trimesh.remesh.subdivide_to_size(
        np.asarray(mesh.vertices), np.asarray(mesh.faces), max_edge=max_edge_m, max_iter=20
    )
    return trimesh.Trimesh(v, f, process=False)


def culling_camera(intrinsics: Intrinsics, settings: CullSettings) -> Intrinsics:
    """The camera used for culling (``resolution_scale`` times the GT camera)."""
    w = max(1, round(intrinsics.width * settings.resolution_scale))
    h = max(1, round(intrinsics.height * settings.resolution_scale))
    return intrinsics.scaled(w, h)


def _dot3(p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``p @ c`` for ``[N, 3]`` by ``[3]``, elementwise (BLAS threads stall under contention)."""
    return p[:, 0] * c[0] + p[:, 1] * c[1] + p[:, 2] * c[2]


def pixel_depths(caster, T_W_C: np.ndarray, camera: Intrinsics, pix: np.ndarray) -> np.ndarray:
    """Z-depth of the depth map of ``caster`` at flat pixel indices ``pix`` (0 on a miss).

    Equal to ``caster.render_depth(T_W_C, camera).ravel()[pix]``, but only the requested pixels
    are ray cast.
    """
    u = (pix % camera.width).astype(np.float32)
    v = (pix // camera.width).astype(np.float32)
    R = T_W_C[:3, :3]
    x = (u - np.float32(camera.cx)) / np.float32(camera.fx)
    y = (v - np.float32(camera.cy)) / np.float32(camera.fy)
    d = np.empty((len(pix), 3), dtype=np.float32)
    for j in range(3):
        d[:, j] = x * R[j, 0] + y * R[j, 1] + R[j, 2]
    t, _, _ = caster.cast(T_W_C[:3, 3], d)
    return np.where(np.isfinite(t), t, np.float32(0.0))


def depth_bounds(caster, poses_W_C: np.ndarray, camera: Intrinsics, step: int = 4):
    """AABB ``(lo [3], hi [3])`` of the depth maps' points at ``poses_W_C``, or None.

    The depth maps are sampled on every ``step``-th pixel in each direction.
    """
    gu, gv = np.meshgrid(np.arange(0, camera.width, step), np.arange(0, camera.height, step))
    pix = (gv * camera.width + gu).ravel()
    x = ((pix % camera.width) - camera.cx) / camera.fx
    y = ((pix // camera.width) - camera.cy) / camera.fy
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for T in np.asarray(poses_W_C, dtype=np.float64):
        z = pixel_depths(caster, T, camera, pix).astype(np.float64)
        ok = z > 0
        if not ok.any():
            continue
        p_C = np.stack([x[ok] * z[ok], y[ok] * z[ok], z[ok]], axis=1)
        p_W = np.stack([_dot3(p_C, T[j, :3]) for j in range(3)], axis=1) + T[:3, 3]
        lo, hi = np.minimum(lo, p_W.min(0)), np.maximum(hi, p_W.max(0))
    return None if not np.isfinite(lo).all() else (lo, hi)


def visibility(mesh, poses_W_C: np.ndarray, camera: Intrinsics, tol_m: float = 0.03, caster=None):
    """Per-vertex ``(in_frustum_any [V], observed_any [V])`` over all poses (see module doc).

    The depth map is ray cast only at the pixels that still-unobserved vertices project to,
    which gives the same result as full depth maps at a fraction of the cost.

    Args:
        mesh: The mesh whose vertices are tested; also the occluder unless ``caster`` is given.
        poses_W_C: ``[N, 4, 4]`` camera poses.
        camera: Intrinsics of the depth maps.
        tol_m: Occlusion tolerance.
        caster: A ``RayCaster`` of the occluding mesh (default: ``mesh`` itself).
    """
    if caster is None:
        from ngm_service.datasets.raycast import RayCaster

        caster = RayCaster(mesh)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    n = len(verts)
    in_frustum = np.zeros(n, dtype=bool)
    observed = np.zeros(n, dtype=bool)
    W, H = camera.width, camera.height
    for T in np.asarray(poses_W_C, dtype=np.float64):
        todo = np.flatnonzero(~observed)
        if len(todo) == 0:
            break
        p = verts[todo] - T[:3, 3]
        R = T[:3, :3]
        z = _dot3(p, R[:, 2])
        front = z > 1e-6
        idx, z, p = todo[front], z[front], p[front]
        u = _dot3(p, R[:, 0]) / z * camera.fx + camera.cx
        v = _dot3(p, R[:, 1]) / z * camera.fy + camera.cy
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        idx, z, u, v = idx[inside], z[inside], u[inside], v[inside]
        if len(idx) == 0:
            continue
        in_frustum[idx] = True
        pix = np.rint(v).astype(np.int64) * W + np.rint(u).astype(np.int64)
        uniq, inverse = np.unique(pix, return_inverse=True)
        d = pixel_depths(caster, T, camera, uniq)[inverse]
        observed[idx[z < d + tol_m]] = True
    return in_frustum, observed


def cull_mesh(
    mesh,
    poses_W_C: np.ndarray | None,
    intrinsics: Intrinsics | None,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    settings: CullSettings | None = None,
):
    """Subdivide and cull ``mesh`` (see module doc).

    Args:
        mesh: The mesh to cull (``trimesh.Trimesh``).
        poses_W_C: GT trajectory ``[N, 4, 4]``; None skips the frustum/occlusion test.
        intrinsics: GT camera (required with ``poses_W_C``).
        bounds: Scene AABB ``(lo, hi)`` before the margin. None means "this mesh is the GT":
            the AABB of its own depth maps at ``poses_W_C``, or its own AABB without poses.
        settings: Parameters; defaults to the protocol's.

    Returns:
        ``(culled, bounds)``: the culled, subdivided ``trimesh.Trimesh`` and the bounds used.
    """
    from ngm_service.datasets.raycast import RayCaster

    s = settings or CullSettings()
    sub = subdivide(mesh, s.max_edge_m)
    verts = np.asarray(sub.vertices)
    faces = np.asarray(sub.faces)
    keep = np.ones(len(faces), dtype=bool)
    if poses_W_C is not None:
        if intrinsics is None:
            raise ValueError("culling by trajectory needs intrinsics")
        poses = np.asarray(poses_W_C, dtype=np.float64)[:: s.pose_stride]
        camera = culling_camera(intrinsics, s)
        caster = RayCaster(sub)
        in_frustum, observed = visibility(sub, poses, camera, s.tol_m, caster=caster)
        keep &= in_frustum[faces].any(axis=1) & observed[faces].any(axis=1)
        if bounds is None:
            bounds = depth_bounds(caster, poses, camera)
    if bounds is None and len(verts):
        bounds = (verts.min(axis=0), verts.max(axis=0))
    if bounds is not None:
        lo, hi = bounds[0] - s.bounds_margin_m, bounds[1] + s.bounds_margin_m
        inside = np.all((verts >= lo) & (verts <= hi), axis=1)
        keep &= inside[faces].any(axis=1)
    return keep_faces(verts, faces, keep), bounds


def keep_faces(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray):
    """A mesh of the kept faces and the vertices they use (no other processing)."""
    import trimesh

    f = faces[keep]
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    return trimesh.Trimesh(vertices[used], inverse.reshape(-1, 3), process=False)
