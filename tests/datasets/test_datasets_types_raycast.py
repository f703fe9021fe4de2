"""Intrinsics conventions and the Embree ray caster against analytic scenes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ngm_service.datasets.raycast import RayCaster, pixel_rays_C
from ngm_service.datasets.se3 import look_at_W_C
from ngm_service.datasets.types import Intrinsics


def test_intrinsics_matrix_and_dict_roundtrip() -> None:
    k = Intrinsics(500.0, 510.0, 319.5, 239.5, 640, 480)
    assert np.array_equal(k.K, [[500, 0, 319.5], [0, 510, 239.5], [0, 0, 1]])
    assert Intrinsics.from_dict(k.to_dict()) == k


def test_scaling_keeps_image_edges_fixed() -> None:
    k = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
    h = k.scaled(600, 340)
    assert (h.fx, h.fy, h.cx, h.cy) == (300.0, 300.0, 299.5, 169.5)
    # The left edge of pixel 0 (u = -0.5) looks along the same ray at both resolutions.
    assert (-0.5 - k.cx) / k.fx == pytest.approx((-0.5 - h.cx) / h.fx)
    assert k.scaled(1200, 680) == k


def test_pixel_rays_follow_the_integer_pixel_centre_convention() -> None:
    k = Intrinsics(100.0, 100.0, 1.0, 0.0, 3, 2)
    d = pixel_rays_C(k).reshape(2, 3, 3)
    assert np.allclose(d[0, 1], [0.0, 0.0, 1.0])  # pixel (u=1, v=0) is the principal point
    assert np.allclose(d[1, 2], [0.01, 0.01, 1.0])


def _wall(z: float = 2.0) -> trimesh.Trimesh:
    """A 20 x 20 m square in the plane z = const, vertex colours red/green/blue/white."""
    v = np.array([[-10, -10, z], [10, -10, z], [10, 10, z], [-10, 10, z]], dtype=float)
    colors = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 255, 255]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], vertex_colors=colors, process=False)


def test_depth_is_z_depth_of_a_fronto_parallel_plane() -> None:
    k = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)
    rgb, depth = RayCaster(_wall(2.0), threads=1).render(np.eye(4), k)
    assert depth.dtype == np.float32 and depth.shape == (24, 32)
    assert np.allclose(depth, 2.0, atol=1e-5)  # z-depth, not ray length
    assert rgb.dtype == np.uint8 and rgb.shape == (24, 32, 3)


def test_tilted_plane_depth_and_miss_is_zero() -> None:
    k = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
    T = look_at_W_C([0.0, 0.0, 0.0], [0.0, 0.3, 1.0], up_W=(0.0, -1.0, 0.0))
    depth = RayCaster(_wall(3.0), threads=2).render_depth(T, k)
    # Back-project every pixel: all points must lie on z = 3 in the world.
    d = pixel_rays_C(k) * depth.reshape(-1, 1)
    p_W = d @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(p_W[:, 2], 3.0, atol=1e-4)
    away = look_at_W_C([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], up_W=(0.0, -1.0, 0.0))
    assert not RayCaster(_wall(3.0)).render_depth(away, k).any()


def test_pixel_centre_convention_at_an_edge() -> None:
    """A half-plane x >= 0 at z = 1 covers exactly the columns with u - cx >= 0."""
    v = np.array([[0, -5, 1], [5, -5, 1], [5, 5, 1], [0, 5, 1]], dtype=float)
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    k = Intrinsics(10.0, 10.0, 4.0, 3.0, 9, 7)
    depth = RayCaster(mesh).render_depth(np.eye(4), k)
    hit_cols = np.flatnonzero(depth[3] > 0)
    assert hit_cols.min() in (4, 5) and hit_cols.max() == 8  # u = 4 is exactly on the edge
    assert np.all(depth[:, :4] == 0)


def test_vertex_colours_are_interpolated_and_colour_functions_are_used() -> None:
    k = Intrinsics(8.0, 8.0, 15.5, 15.5, 32, 32)
    rgb, _ = RayCaster(_wall(1.0)).render(np.eye(4), k)
    assert rgb.reshape(-1, 3).std(axis=0).min() > 5  # colour varies across the image
    red_corner = rgb[0, 0]  # looks towards (-x, -y): the red vertex
    assert red_corner[0] > red_corner[1] and red_corner[0] > red_corner[2]

    def stripes(p_W: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
        return np.where((np.floor(p_W[:, :1]) % 2) == 0, 200, 20).repeat(3, 1).astype(np.uint8)

    rgb2, depth2 = RayCaster(_wall(1.0), color_fn=stripes).render(np.eye(4), k)
    assert set(np.unique(rgb2)) == {20, 200}
    assert np.allclose(depth2, 1.0, atol=1e-5)


def test_threads_do_not_change_results() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    k = Intrinsics(400.0, 400.0, 159.5, 119.5, 320, 240)
    T = look_at_W_C([0.0, -4.0, 0.5], [0.0, 0.0, 0.0])
    a = RayCaster(mesh, threads=1).render(T, k)
    b = RayCaster(mesh, threads=3).render(T, k)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    hit = a[1] > 0
    assert 0.1 < hit.mean() < 0.9 and np.all(a[1][hit] > 2.9) and np.all(a[1][hit] < 4.0)
