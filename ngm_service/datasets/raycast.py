"""Fast CPU ray casting of triangle meshes into pinhole RGB-D images (Embree via ``embreex``).

The Embree scene is built once per :class:`RayCaster`. One call casts one ray per pixel,
through the pixel centre ``((u - cx) / fx, (v - cy) / fy, 1)`` (see ``types`` for the
convention), with the camera-frame direction left unnormalised so that Embree's ray parameter
*is* the z-depth. Embree reports the triangle id and the barycentric coordinates of the first
hit; colour is interpolated from the mesh's vertex colours at those barycentrics, or taken from
a user colour function evaluated at the world hit point. Triangles are hit from both sides.

When ``embreex`` is missing, trimesh's pure-numpy ray/triangle intersector is used instead
(same results, orders of magnitude slower).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from ngm_service.datasets.types import Intrinsics

if TYPE_CHECKING:
    import trimesh

#: Bumped whenever rendered output can change; part of every render-cache key.
RENDERER_VERSION = "ngm-raycast-1"

ColorFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``color_fn(p_W [N, 3] float, face_ids [N] int) -> rgb uint8 [N, 3]``."""


def pixel_rays_C(intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions with unit z, one per pixel, row-major.

    Args:
        intrinsics: Camera intrinsics.

    Returns:
        float32 ``[H * W, 3]`` directions ``((u - cx) / fx, (v - cy) / fy, 1)``.
    """
    k = intrinsics
    u = (np.arange(k.width, dtype=np.float64) - k.cx) / k.fx
    v = (np.arange(k.height, dtype=np.float64) - k.cy) / k.fy
    d = np.empty((k.height, k.width, 3), dtype=np.float32)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d.reshape(-1, 3)


class RayCaster:
    """Renders z-depth and colour of a triangle mesh from pinhole cameras.

    Args:
        mesh: The scene; vertices in metres (world frame ``W``).
        color_fn: Optional procedural colour ``f(p_W, face_ids) -> uint8 [N, 3]``. When None,
            colour is the barycentric interpolation of the mesh's vertex colours (face colours
            and textures are converted to vertex colours); a mesh without colour renders a
            normal-shaded grey so that colour still varies.
        threads: Worker threads per cast (Embree releases the GIL); default
            ``min(4, os.cpu_count())``. Results do not depend on it.
    """

    def __init__(
        self,
        mesh: trimesh.Trimesh,
        color_fn: ColorFn | None = None,
        threads: int | None = None,
    ) -> None:
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        if len(faces) == 0:
            raise ValueError("cannot ray cast an empty mesh")
        self._origin_W = vertices.min(axis=0)  # shift for float32 precision inside Embree
        self._vertices = vertices
        self._faces = faces
        self._color_fn = color_fn
        self._threads = max(1, int(threads if threads is not None else min(4, os.cpu_count() or 1)))
        if color_fn is None:
            tri = _triangle_colors(mesh)  # [F, 3, 3]
            self._c0 = np.ascontiguousarray(tri[:, 0])
            self._e1 = np.ascontiguousarray(tri[:, 1] - tri[:, 0])
            self._e2 = np.ascontiguousarray(tri[:, 2] - tri[:, 0])
        self._dir_cache: dict[Intrinsics, np.ndarray] = {}
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError:  # pragma: no cover - exercised only without embreex
            import trimesh.ray.ray_triangle as ray_triangle

            self._scene = None
            self._fallback = ray_triangle.RayMeshIntersector(mesh)
        else:
            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(
                scene=self._scene,
                vertices=(vertices - self._origin_W).astype(np.float32),
                indices=faces.astype(np.int32),
            )
            self._fallback = None

    @property
    def uses_embree(self) -> bool:
        """True when the fast Embree backend is active."""
        return self._scene is not None

    def cast(
        self, origins_W: np.ndarray, directions_W: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast arbitrary rays and return the first hit of each.

        Args:
            origins_W: ``[N, 3]`` ray origins (world), or one ``[3]`` origin shared by all rays.
            directions_W: ``[N, 3]`` directions, not necessarily unit length.

        Returns:
            ``(t, face_ids, bary)``: the ray parameter of the hit in units of the given direction
            length (float32 ``[N]``, ``inf`` on a miss), the triangle id (int32 ``[N]``, -1 on a
            miss) and the barycentric weights ``(w1, w2)`` of the triangle's second and third
            vertex (float32 ``[N, 2]``; the first vertex has ``1 - w1 - w2``).
        """
        directions_W = np.ascontiguousarray(directions_W, dtype=np.float32).reshape(-1, 3)
        n = len(directions_W)
        origins_W = np.asarray(origins_W, dtype=np.float64)
        o = np.empty((n, 3), dtype=np.float32)
        o[:] = (origins_W - self._origin_W).astype(np.float32)
        if self._scene is None:  # pragma: no cover
            return self._cast_fallback(o.astype(np.float64) + self._origin_W, directions_W)
        chunks = _split(n, self._threads)
        if len(chunks) == 1:
            parts = [self._run(o, directions_W)]
        else:
            parts = list(
                _executor(self._threads).map(lambda s: self._run(o[s], directions_W[s]), chunks)
            )
        t = np.concatenate([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
        face_ids = np.concatenate([p[1] for p in parts]) if len(parts) > 1 else parts[0][1]
        bary = np.concatenate([p[2] for p in parts]) if len(parts) > 1 else parts[0][2]
        return t, face_ids, bary

    def _run(self, o, d):
        res = self._scene.run(o, d, output=1)
        face_ids = np.asarray(res["primID"], dtype=np.int32)
        miss = face_ids < 0
        t = np.asarray(res["tfar"], dtype=np.float32)
        t[miss] = np.inf
        bary = np.empty((len(d), 2), dtype=np.float32)
        bary[:, 0] = res["u"]
        bary[:, 1] = res["v"]
        bary[miss] = 0.0
        return t, face_ids, bary

    def render(self, T_W_C: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Render colour and z-depth.

        The image is split into row blocks, one per thread; each block is traced and shaded
        independently (Embree and numpy release the GIL), so results do not depend on threads.

        Args:
            T_W_C: 4x4 camera-to-world pose (OpenCV camera).
            intrinsics: Camera intrinsics and image size.

        Returns:
            ``(rgb, depth_m)``: uint8 ``[H, W, 3]`` (black where nothing is hit) and float32
            ``[H, W]`` z-depth in metres (0 where nothing is hit).
        """
        T_W_C = np.asarray(T_W_C, dtype=np.float64)
        d_C = self._camera_rays(intrinsics)
        chunks = _split(len(d_C), self._threads) if self._scene is not None else [slice(None)]
        if len(chunks) == 1:
            parts = [self._render_rays(T_W_C, d_C)]
        else:
            ex = _executor(self._threads)
            parts = list(ex.map(lambda sl: self._render_rays(T_W_C, d_C[sl]), chunks))
        rgb = np.concatenate([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
        depth = np.concatenate([p[1] for p in parts]) if len(parts) > 1 else parts[0][1]
        shape = (intrinsics.height, intrinsics.width)
        return rgb.reshape(*shape, 3), depth.reshape(shape)

    def render_depth(self, T_W_C: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
        """Render z-depth only (float32 ``[H, W]`` metres, 0 where nothing is hit)."""
        T_W_C = np.asarray(T_W_C, dtype=np.float64)
        d_W = _rotate(self._camera_rays(intrinsics), T_W_C[:3, :3])
        t, face_ids, _ = self.cast(T_W_C[:3, 3], d_W)
        depth = np.where(face_ids >= 0, t, np.float32(0.0)).astype(np.float32, copy=False)
        return depth.reshape(intrinsics.height, intrinsics.width)

    def _render_rays(self, T_W_C: np.ndarray, d_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trace and shade one block of camera rays (single-threaded)."""
        d_W = _rotate(d_C, T_W_C[:3, :3])
        o = np.empty_like(d_W)
        o[:] = (T_W_C[:3, 3] - self._origin_W).astype(np.float32)
        if self._scene is None:  # pragma: no cover
            origins = np.broadcast_to(T_W_C[:3, 3], d_W.shape)
            t, face_ids, bary = self._cast_fallback(origins, d_W)
        else:
            t, face_ids, bary = self._run(o, d_W)
        hit = face_ids >= 0
        all_hit = bool(hit.all())
        if self._color_fn is not None:
            rgb = np.zeros((len(face_ids), 3), dtype=np.uint8)
            d_h, t_h, f_h = (d_W, t, face_ids) if all_hit else (d_W[hit], t[hit], face_ids[hit])
            p_W = d_h * t_h[:, None]
            p_W += T_W_C[:3, 3].astype(np.float32)
            col = np.asarray(self._color_fn(p_W, f_h.astype(np.int64)), dtype=np.uint8)
            if all_hit:
                rgb = col
            else:
                rgb[hit] = col
        else:
            f = face_ids if all_hit else np.where(hit, face_ids, 0)
            col = self._c0.take(f, axis=0)
            col += self._e1.take(f, axis=0) * bary[:, :1]
            col += self._e2.take(f, axis=0) * bary[:, 1:]
            np.clip(col, 0.0, 255.0, out=col)
            rgb = col.astype(np.uint8)
            if not all_hit:
                rgb[~hit] = 0
        depth = t if all_hit else np.where(hit, t, np.float32(0.0))
        return rgb, depth.astype(np.float32, copy=False)

    # -- internals ---------------------------------------------------------------------------

    def _camera_rays(self, intrinsics: Intrinsics) -> np.ndarray:
        d_C = self._dir_cache.get(intrinsics)
        if d_C is None:
            d_C = pixel_rays_C(intrinsics)
            self._dir_cache = {intrinsics: d_C}  # keep one: the common case is a fixed camera
        return d_C

    def _cast_fallback(self, origins_W, directions_W):  # pragma: no cover
        d = directions_W.astype(np.float64)
        face_ids = np.asarray(self._fallback.intersects_first(origins_W, d), dtype=np.int32)
        n = len(face_ids)
        t = np.full(n, np.inf, dtype=np.float32)
        bary = np.zeros((n, 2), dtype=np.float32)
        hit = face_ids >= 0
        tri = self._vertices[self._faces[face_ids[hit]]]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        normal = np.cross(e1, e2)
        th = np.einsum("ij,ij->i", normal, tri[:, 0] - origins_W[hit])
        th /= np.einsum("ij,ij->i", normal, d[hit])
        t[hit] = th
        from trimesh.triangles import points_to_barycentric

        p = origins_W[hit] + d[hit] * th[:, None]
        bary[hit] = points_to_barycentric(tri, p)[:, 1:]
        return t, face_ids, bary


def _rotate(d_C: np.ndarray, R_W_C: np.ndarray) -> np.ndarray:
    """World directions ``R_W_C @ d`` of camera rays with unit z (so ray parameter = z-depth).

    Elementwise rather than a BLAS matmul: ``[N, 3] x [3, 3]`` products are slow in BLAS under
    CPU contention.
    """
    R = np.asarray(R_W_C, dtype=np.float32)
    x, y = d_C[:, 0], d_C[:, 1]
    d_W = np.empty_like(d_C)
    for j in range(3):
        np.multiply(x, R[j, 0], out=d_W[:, j])
        d_W[:, j] += y * R[j, 1]
        d_W[:, j] += R[j, 2]
    return d_W


def _split(n: int, threads: int) -> list[slice]:
    """Contiguous chunks for ``threads`` workers; one chunk for small batches."""
    if threads <= 1 or n < 32768:
        return [slice(0, n)]
    step = -(-n // threads)
    return [slice(i, min(n, i + step)) for i in range(0, n, step)]


_EXECUTORS: dict[int, ThreadPoolExecutor] = {}


def _executor(threads: int) -> ThreadPoolExecutor:
    """A process-wide thread pool (Embree releases the GIL while it traces)."""
    ex = _EXECUTORS.get(threads)
    if ex is None:
        ex = _EXECUTORS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="ngm-raycast")
    return ex


def _triangle_colors(mesh) -> np.ndarray:
    """Per-triangle vertex colours ``[F, 3, 3]`` float32 (RGB, 0..255)."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    visual = mesh.visual
    try:
        kind = visual.kind
        if kind == "texture":
            visual = visual.to_color()
            kind = visual.kind
        if kind == "vertex":
            colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.float32)
            return colors[faces]
        if kind == "face":
            fc = np.asarray(visual.face_colors)[:, :3].astype(np.float32)
            return np.repeat(fc[:, None, :], 3, axis=1)
    except (AttributeError, ValueError):
        pass
    # No colour: shade by the face normal so that images still carry contrast.
    normals = np.asarray(mesh.face_normals, dtype=np.float32)
    grey = 120.0 + 60.0 * normals @ np.array([0.3, 0.5, 0.8], dtype=np.float32)
    return np.repeat(np.repeat(grey[:, None, None], 3, axis=1), 3, axis=2)
