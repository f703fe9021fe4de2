"""Culling removes what no GT camera sees; ICP undoes a small misalignment."""

from __future__ import annotations

import numpy as np
import trimesh

from ngm_service.datasets.raycast import RayCaster
from ngm_service.datasets.se3 import look_at_W_C, so3_exp
from ngm_service.datasets.types import Intrinsics
from ngm_service.eval import cull_mesh, evaluate_mesh, icp_point_to_plane
from ngm_service.eval.culling import pixel_depths

K = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)


def _scene() -> tuple[trimesh.Trimesh, trimesh.Trimesh, trimesh.Trimesh]:
    """An 8x6x3 m room, a closed cube with a hidden cube inside, and a box at the far -x end."""
    room = trimesh.creation.box(extents=(8, 6, 3))
    room.apply_translation((0, 0, 1.5))
    room.invert()  # inward facing (culling does not care, colours would)
    cube = trimesh.creation.box(extents=(1, 1, 1))
    cube.apply_translation((2.0, 0, 0.5))
    hidden = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    hidden.apply_translation((2.0, 0, 0.5))
    far = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    far.apply_translation((-3.5, 0, 0.25))
    return room, trimesh.util.concatenate([cube, hidden]), far


def _poses() -> np.ndarray:
    """Cameras at x = 0 looking towards +x only (the -x half of the room is never in view)."""
    return np.stack(
        [look_at_W_C([0.0, y, 1.5], [4.0, y * 0.5, 0.8]) for y in np.linspace(-1.5, 1.5, 8)]
    )


def test_culling_removes_hidden_and_out_of_view_geometry() -> None:
    room, cubes, far = _scene()
    mesh = trimesh.util.concatenate([room, cubes, far])
    culled, bounds = cull_mesh(mesh, _poses(), K)
    c = culled.triangles_center
    in_hidden = np.all(np.abs(c - [2.0, 0, 0.5]) < 0.21, axis=1)
    in_far = np.all(np.abs(c - [-3.5, 0, 0.25]) < 0.26, axis=1)
    assert not in_hidden.any()  # occluded by the outer cube
    assert not in_far.any()  # behind every camera
    assert (np.abs(c[:, 0] - 2.5) < 0.01).any()  # the visible cube face is kept
    assert (np.abs(c[:, 0] - 4.0) < 0.01).sum() > 100  # the far +x wall is kept (subdivided)
    assert culled.edges_unique_length.max() <= 0.1 + 1e-9
    assert bounds[0][0] > -1.0 and np.isclose(bounds[1][0], 4.0, atol=0.01)
    # Without a trajectory only the bounds (the mesh's own AABB) apply: nothing is removed.
    whole, _ = cull_mesh(mesh, None, None)
    assert whole.area == np.float64(mesh.area) or np.isclose(whole.area, mesh.area)


def test_predicted_mesh_is_culled_with_the_gt_bounds() -> None:
    room, cubes, _ = _scene()
    gt = trimesh.util.concatenate([room, cubes])
    outside = trimesh.creation.box(extents=(1, 1, 1))
    outside.apply_translation((6.0, 0, 1.0))  # beyond the +x wall, outside the GT bounds
    pred = trimesh.util.concatenate([gt, outside])
    kw = {"trajectory_W_C": _poses(), "intrinsics": K, "samples": 60_000}
    m_gt = evaluate_mesh(gt, gt, **kw)
    m_pred = evaluate_mesh(pred, gt, **kw)
    assert m_gt["f1_5cm"] > 0.995
    assert m_pred["acc_ratio_5cm"] > 0.995  # the outside box is culled away
    m_raw = evaluate_mesh(pred, gt, cull=False, samples=60_000)
    assert m_raw["acc_ratio_5cm"] < m_pred["acc_ratio_5cm"] - 0.02


def test_pixel_depths_equal_the_full_depth_map() -> None:
    room, cubes, far = _scene()
    caster = RayCaster(trimesh.util.concatenate([room, cubes, far]))
    T = _poses()[2]
    full = caster.render_depth(T, K).ravel()
    pix = np.array([0, 17, 2400, 4799, 1234])
    assert np.allclose(pixel_depths(caster, T, K, pix), full[pix], atol=1e-6)


def test_icp_recovers_a_small_rigid_misalignment() -> None:
    from ngm_service.datasets.synthetic import make_scene

    gt = make_scene("room", seed=0).colored_mesh(0.2)
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.radians([0.5, -0.7, 2.0]))
    T[:3, 3] = [0.03, -0.02, 0.01]
    moved = gt.copy()
    moved.apply_transform(T)
    est = icp_point_to_plane(moved.vertices, gt.vertices, gt.vertex_normals)
    assert np.allclose(est @ T, np.eye(4), atol=2e-3)
    aligned = evaluate_mesh(moved, gt, align=True, samples=30_000)
    raw = evaluate_mesh(moved, gt, samples=30_000)
    assert aligned["acc_median_cm"] < raw["acc_median_cm"] - 1.0
    assert aligned["f1_5cm"] > raw["f1_5cm"]
