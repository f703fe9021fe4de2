"""Wire values: what ``NgmClient`` gets over loopback Zenoh equals what the served ``Mapper``
answers in the same process, and both match the analytic box room: SDF on both sides of the
walls and unobserved far outside, gradient, colour, rendered depth and colour, mesh vertices as
arrays, PLY and GLB.

The service runs in lockstep (3 steps per keyframe) so that the map stands still once the last
keyframe's steps are done, and the comparison with the mapper can be exact.
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import tiny_settings
from qboxroom import ROOM_MAX, ROOM_MIN, caster, render_keyframes, room_sdf, wall_color

from ngm_client import NgmClient
from ngm_service.app import start_service
from ngm_service.datasets.types import Intrinsics as DsIntrinsics
from ngm_service.transport.session import bound_locators, hermetic_config

N_KEYFRAMES, STEPS = 12, 3


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[Any, NgmClient]]:
    """(service, client) after the box room's keyframes and their training steps."""
    router = zenoh.open(hermetic_config("router", listen=["tcp/127.0.0.1:0"], adminspace=True))
    locator = bound_locators(router)[0]
    settings = tiny_settings(
        locator,
        engine={"mode": "lockstep"},
        training={"iterations_per_frame": STEPS, "learning_rate": 0.005},
    )
    svc = start_service(settings)
    ngm = NgmClient.connect(locator, timeout_s=30.0)
    try:
        ngm.wait_until_ready(60.0)
        for kf in render_keyframes(N_KEYFRAMES, 96, 72):
            ngm.add_keyframe(
                kf.keyframe_id, kf.rgb, kf.depth_m, kf.intrinsics, kf.T_W_C,
                timestamp_s=kf.timestamp_s,
            )  # fmt: skip
        deadline = time.monotonic() + 120
        while ngm.status().iterations < N_KEYFRAMES * STEPS:
            assert time.monotonic() < deadline, "lockstep training did not finish"
            time.sleep(0.1)
        time.sleep(0.3)  # the last step's write-back and status
        yield svc, ngm
    finally:
        ngm.close()
        svc.close()
        router.close()


def _probe_points() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    p = rng.uniform(ROOM_MIN - 0.08, ROOM_MAX + 0.08, (30000, 3))
    d = room_sdf(p)
    return {
        "near": p[np.abs(d) < 0.015],
        "inside": p[(d > 0.03) & (d < 0.07)],
        "behind": p[(d < -0.03) & (d > -0.07)],
        "far": np.array([[40.0, 0.0, 1.0], [1.5, 1.2, -30.0], [-25.0, -25.0, 25.0]]),
    }


def test_wire_values_sdf_equal_the_mapper_and_the_room(served) -> None:
    svc, ngm = served
    mapper = svc.engine.mapper
    pts = _probe_points()
    for name, p in pts.items():
        got = ngm.sdf(p, with_grad=True, with_color=True)
        ref = mapper.sdf(p.astype(np.float32), with_grad=True, with_color=True)
        assert got.map_version == mapper.map_version, name
        np.testing.assert_array_equal(got.observed, ref.observed, err_msg=name)
        np.testing.assert_allclose(got.sdf_m, ref.sdf_m, rtol=0, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(got.grad, ref.grad, rtol=0, atol=1e-5, err_msg=name)
        np.testing.assert_array_equal(got.color, ref.color, err_msg=name)
    near = ngm.sdf(pts["near"], with_grad=True, with_color=True)
    inside, behind = ngm.sdf(pts["inside"]), ngm.sdf(pts["behind"])
    far = ngm.sdf(pts["far"])
    assert not far.observed.any()  # far outside every field: unobserved, not free
    # measured 0.85 each: the cameras see most of the walls, and up to tau behind them
    assert near.observed.mean() > 0.75 and inside.observed.mean() > 0.75
    assert behind.observed.mean() > 0.7
    err = np.abs(near.sdf_m[near.observed] - room_sdf(pts["near"][near.observed]))
    assert np.quantile(err, 0.9) < 0.015  # measured 0.008 with the prior alone
    assert np.mean(inside.sdf_m[inside.observed] > 0.01) > 0.97
    assert np.mean(behind.sdf_m[behind.observed] < -0.005) > 0.95  # the negative side


def _room_normal(p: np.ndarray) -> np.ndarray:
    """Inward unit normal of the nearest wall (the SDF's gradient inside the room)."""
    gaps = np.concatenate([p - ROOM_MIN, ROOM_MAX - p], axis=1)  # [N, 6]
    axis = np.argmin(gaps, axis=1)
    n = np.zeros_like(p)
    n[np.arange(len(p)), axis % 3] = np.where(axis < 3, 1.0, -1.0)
    return n


def test_wire_values_gradient_and_colour_match_the_room(served) -> None:
    _, ngm = served
    p = _probe_points()["inside"]
    res = ngm.sdf(p, with_grad=True, with_color=True)
    ok = res.observed & (np.linalg.norm(res.grad, axis=1) > 0.5)
    assert ok.mean() > 0.8
    g = res.grad[ok] / np.linalg.norm(res.grad[ok], axis=1, keepdims=True)
    cos = (g * _room_normal(p[ok])).sum(1)
    assert np.median(cos) > 0.95  # points into the room, away from the nearest wall
    # colour on the walls: the rendered colour function at the surface point
    near = _probe_points()["near"]
    got = ngm.sdf(near, with_color=True)
    on = got.observed
    err = np.abs(got.color[on].astype(float) - wall_color(near)[on])
    assert np.median(err) < 6 and np.quantile(err, 0.9) < 20  # of 255


def test_wire_values_rendered_view_equals_the_mapper_and_the_ray_cast(served) -> None:
    svc, ngm = served
    kf = render_keyframes(N_KEYFRAMES, 96, 72)[1]
    K = kf.intrinsics
    view = ngm.render(kf.T_W_C, K, K.width, K.height)
    ref = svc.engine.mapper.render(kf.T_W_C, K)
    assert view.depth_m.shape == (K.height, K.width) and view.rgb.shape == (K.height, K.width, 3)
    np.testing.assert_allclose(view.depth_m, ref.depth_m, rtol=0, atol=1e-4)
    assert np.abs(view.rgb.astype(int) - ref.rgb.astype(int)).max() <= 1
    gt_rgb, gt_depth = caster().render(kf.T_W_C, DsIntrinsics(K.fx, K.fy, K.cx, K.cy, 96, 72))
    valid = (gt_depth > 0) & (view.depth_m > 0)
    assert valid.mean() > 0.8
    assert np.median(np.abs(view.depth_m[valid] - gt_depth[valid])) < 0.03
    rgb_err = np.abs(view.rgb[valid].astype(float) - gt_rgb[valid].astype(float))
    assert np.median(rgb_err) < 12


def test_wire_values_mesh_as_arrays_ply_and_glb(served) -> None:
    import trimesh

    svc, ngm = served
    arrays = ngm.mesh(0.03, format="arrays")
    ref = svc.engine.mapper.mesh(0.03)
    np.testing.assert_array_equal(arrays.vertices, ref.vertices_W)
    np.testing.assert_array_equal(arrays.faces, ref.faces)
    assert arrays.num_faces > 2000
    dist = np.abs(room_sdf(arrays.vertices.astype(np.float64)))
    assert np.median(dist) < 0.005 and np.quantile(dist, 0.95) < 0.015  # on the walls
    for fmt, ftype in (("ply", "ply"), ("glb", "glb")):
        blob = ngm.mesh(0.03, format=fmt)
        mesh = trimesh.load(io.BytesIO(blob.data), file_type=ftype, process=False, force="mesh")
        assert len(mesh.vertices) == len(arrays.vertices), fmt
        np.testing.assert_allclose(mesh.vertices, arrays.vertices, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, arrays.faces)
