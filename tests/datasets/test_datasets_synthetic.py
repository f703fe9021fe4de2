"""Synthetic rooms and apartments: determinism, geometry, trajectories, PLY export, noise."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from ngm_service.datasets import open_dataset
from ngm_service.datasets.se3 import inv, rotation_angle_deg
from ngm_service.datasets.synthetic import make_scene
from ngm_service.datasets.synthetic.noise import kinect_noise

SMALL = "width=64&height=48"


@pytest.mark.parametrize("kind", ["room", "apartment"])
def test_scenes_are_deterministic_by_seed(kind: str) -> None:
    a = open_dataset(f"synthetic:{kind}?seed=5&frames=20&{SMALL}")
    b = open_dataset(f"synthetic:{kind}?seed=5&frames=20&{SMALL}")
    c = open_dataset(f"synthetic:{kind}?seed=6&frames=20&{SMALL}")
    assert np.array_equal(a.scene.vertices, b.scene.vertices)
    assert np.array_equal(a.poses_W_C, b.poses_W_C)
    fa, fb = a[7], b[7]
    assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth_m, fb.depth_m)
    assert a.scene.vertices.shape != c.scene.vertices.shape or not np.allclose(
        a.scene.vertices, c.scene.vertices
    )


def test_apartment_has_four_rooms_joined_by_doors_and_a_closed_loop() -> None:
    ds = open_dataset(f"synthetic:apartment?seed=0&frames=300&{SMALL}")
    layout = ds.scene.layout
    assert len(layout.rooms) == 4 and len(layout.doors) == 4
    P = ds.poses_W_C
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.1 and steps.max() < 1.5 * np.median(steps)  # fine, even spacing
    turns = rotation_angle_deg(np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3]))
    assert turns.max() < 10.0 and np.median(turns) < 3.0  # consecutive frames overlap
    last_to_first = inv(P[-1]) @ P[0]
    assert np.linalg.norm(last_to_first[:3, 3]) < 0.1  # the loop returns to its start
    assert rotation_angle_deg(last_to_first[:3, :3]) < 5.0
    # The path visits every room.
    xy = P[:, :2, 3]
    for room in layout.rooms:
        inside = (
            (xy[:, 0] > room.x0)
            & (xy[:, 0] < room.x1)
            & (xy[:, 1] > room.y0)
            & (xy[:, 1] < room.y1)
        )
        assert inside.sum() > 20
    assert ds.is_loop


@pytest.mark.parametrize("kind", ["room", "apartment"])
def test_frames_see_textured_geometry_at_sane_depths(kind: str) -> None:
    ds = open_dataset(f"synthetic:{kind}?seed=2&frames=40&width=80&height=60")
    for i in range(0, 40, 8):
        f = ds[i]
        assert f.depth_m.dtype == np.float32 and f.rgb.dtype == np.uint8
        assert (f.depth_m > 0).all()  # closed rooms: every ray hits
        assert f.depth_m.min() > 0.3  # the camera never grazes geometry
        assert f.rgb.reshape(-1, 3).std(axis=0).mean() > 8  # colour varies
    k = ds.intrinsics
    assert (k.width, k.height, k.fx, k.cx) == (80, 60, 525 * 80 / 640, 39.5)


def test_write_ply_roundtrip_with_vertex_colours(tmp_path) -> None:
    scene = make_scene("room", seed=1)
    path = scene.write_ply(tmp_path / "room.ply", max_edge_m=0.25)
    mesh = trimesh.load(path, process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.area == pytest.approx(scene.mesh.area, rel=1e-6)
    lo, hi = mesh.bounds
    assert np.allclose(lo, scene.mesh.bounds[0]) and np.allclose(hi, scene.mesh.bounds[1])
    colors = mesh.visual.vertex_colors[:, :3]
    assert colors.std(axis=0).mean() > 10
    ds = open_dataset("synthetic:room?seed=1&frames=4&width=32&height=24")
    assert ds.gt_mesh_path.exists() and ds.gt_mesh_path.suffix == ".ply"


def test_kinect_noise_is_off_by_default_deterministic_and_depth_dependent() -> None:
    clean = open_dataset(f"synthetic:room?seed=0&frames=4&{SMALL}")
    noisy = open_dataset(f"synthetic:room?seed=0&frames=4&{SMALL}&noise=1")
    d0, d1 = clean[1].depth_m, noisy[1].depth_m
    assert not np.array_equal(d0, d1) and np.array_equal(d1, noisy[1].depth_m)
    ok = d1 > 0
    assert 0.9 < ok.mean() < 1.0
    assert np.median(np.abs(d1[ok] - d0[ok])) < 0.02
    flat = np.full((200, 200), 1.0, np.float32)
    far = np.full((200, 200), 4.0, np.float32)
    e_near = np.abs(kinect_noise(flat, 0, 0) - 1.0)[kinect_noise(flat, 0, 0) > 0].std()
    e_far = np.abs(kinect_noise(far, 0, 0) - 4.0)[kinect_noise(far, 0, 0) > 0].std()
    assert e_far > 3 * e_near
    assert not kinect_noise(np.full((4, 4), 0.2, np.float32), 0, 0).any()  # below min range


@pytest.mark.parametrize("rooms", [2, 3])
def test_small_apartments_join_their_rooms_in_a_ring_the_loop_visits(rooms: int) -> None:
    ds = open_dataset(f"synthetic:apartment?rooms={rooms}&seed=1&frames=120&{SMALL}")
    layout = ds.scene.layout
    assert len(layout.rooms) == rooms and len(layout.doors) == rooms
    assert ds.name == f"synthetic/apartment{rooms}-seed1" and ds.is_loop
    P = ds.poses_W_C
    last_to_first = inv(P[-1]) @ P[0]
    assert np.linalg.norm(last_to_first[:3, 3]) < 0.1
    xy = P[:, :2, 3]
    for room in layout.rooms:
        inside = (xy[:, 0] > room.x0) & (xy[:, 0] < room.x1)
        inside &= (xy[:, 1] > room.y0) & (xy[:, 1] < room.y1)
        assert inside.sum() > 15
    surface, _ = trimesh.sample.sample_surface_even(ds.scene.mesh, 50_000, seed=0)
    gap = cKDTree(surface).query(P[:, :3, 3])[0].min()
    assert gap > 0.4  # the camera never grazes a wall, a door jamb or furniture
    assert (ds[60].depth_m > 0.3).all()


def test_four_rooms_is_the_default_apartment_and_rooms_is_apartment_only() -> None:
    default = make_scene("apartment", seed=3)
    four = make_scene("apartment", seed=3, rooms=4)
    assert np.array_equal(default.vertices, four.vertices) and default.name == four.name
    with pytest.raises(ValueError, match="rooms=5"):
        make_scene("apartment", seed=3, rooms=5)
    with pytest.raises(ValueError, match="rooms=2"):
        open_dataset("synthetic:room?rooms=2")


def test_extra_laps_repeat_the_loop_and_only_whole_laps_are_loops() -> None:
    one = open_dataset(f"synthetic:apartment?rooms=2&frames=40&{SMALL}")
    more = open_dataset(f"synthetic:apartment?rooms=2&frames=40&laps=1.5&{SMALL}")
    two = open_dataset(f"synthetic:apartment?rooms=2&frames=40&laps=2&{SMALL}")
    assert (len(one), len(more), len(two)) == (40, 60, 80)
    assert np.allclose(more.poses_W_C[:40], one.poses_W_C)
    assert np.allclose(more.poses_W_C[40:], one.poses_W_C[:20])
    assert np.all(np.diff(more.timestamps_s) > 0)
    assert one.is_loop and two.is_loop and not more.is_loop
    with pytest.raises(ValueError, match="laps"):
        open_dataset("synthetic:apartment?laps=0.5")
