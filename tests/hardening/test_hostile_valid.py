"""Hostile input that is well formed: what each request must get, written down by hand (not
derived from the schema decoder), through the client against a real service.

Refused with INVALID_REQUEST naming the field: rotations off by more than the tolerance,
reflections, a keyframe beyond 100 km, an SDF query one point over the limit. Accepted and
served: rotations within the tolerance, a keyframe 90 km away, a keyframe without valid depth,
an SDF query at the limit, an empty graph update, a mesh of an empty box, a 1x1 render. A 1x1
image in a map of 64x48 keyframes is refused naming the image size (a map's keyframe store
holds one size). Afterwards the map near the first keyframes answers as before and the service
still serves.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmInvalidRequest

MAX_POINTS = 20_000


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


@pytest.fixture
def ngm(make_service, zrouter: str, frames: list[Any]) -> Any:
    make_service(
        engine={"mode": "lockstep"},
        training={"iterations_per_frame": 1},
        transport={"max_query_points": MAX_POINTS},
    )
    client = NgmClient.connect(zrouter, timeout_s=60.0)
    client.wait_until_ready(60.0)
    for i, f in enumerate(frames[:2]):
        client.add_keyframe(i, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    yield client
    client.close()


def _send(ngm: NgmClient, kid: int, frame: Any, T: np.ndarray, **images: Any) -> Any:
    rgb, depth = images.get("rgb", frame.rgb), images.get("depth", frame.depth_m)
    return ngm.add_keyframe(kid, rgb, depth, images.get("intrinsics", frame.intrinsics), T)


def test_poses_outside_the_tolerance_are_refused_naming_the_field(ngm, frames) -> None:
    f = frames[2]
    sheared = f.T_W_C.copy()
    sheared[:3, :3] *= 1.05  # max|RᵀR - I| ~ 0.1
    with pytest.raises(NgmInvalidRequest, match=r"T_W_C.*orthonormal"):
        _send(ngm, 10, f, sheared)
    mirrored = f.T_W_C.copy()
    mirrored[:3, 0] *= -1.0  # orthonormal, det -1
    with pytest.raises(NgmInvalidRequest, match="T_W_C"):
        _send(ngm, 11, f, mirrored)
    with pytest.raises(NgmInvalidRequest, match="poses"):
        ngm.update_graph(1, {0: sheared})
    off = f.T_W_C.copy()
    off[:3, :3] = off[:3, :3] @ (np.eye(3) + np.diag([4e-3, -4e-3, 0.0]))  # within 1e-2
    assert not _send(ngm, 12, f, off).duplicate
    ngm.update_graph(2, {12: off})
    st = ngm.status()
    assert st.keyframes == 3 and st.last_graph_seq in (None, 2)  # 10, 11 were never stored


def test_extreme_but_valid_requests_are_served(ngm, frames) -> None:
    f = frames[0]
    probes = np.random.default_rng(0).uniform(-1.0, 1.0, (256, 3)).astype(np.float32)
    probes += f.T_W_C[:3, 3].astype(np.float32)
    before = ngm.sdf(probes)
    fields = ngm.status().fields
    far = f.T_W_C @ _rot_z(30.0)
    beyond = far.copy()
    beyond[:3, 3] += [1.01e5, 0.0, 0.0]
    with pytest.raises(NgmInvalidRequest, match="translation"):  # beyond MAX_TRANSLATION_M
        _send(ngm, 20, f, beyond)
    far[:3, 3] += [9e4, 0.0, 0.0]  # 90 km: the farthest a local map's pose may be
    assert not _send(ngm, 20, f, far).duplicate
    K = f.intrinsics
    one = {"fx": K.fx / K.width, "fy": K.fy / K.height, "cx": 0.5, "cy": 0.5}
    one |= {"width": 1, "height": 1}
    lone = far.copy()
    lone[:3, 3] += [0.0, 1e3, 0.0]  # away from the probes: one pixel changes the map there
    with pytest.raises(NgmInvalidRequest, match="image size"):  # one size per map's store
        _send(ngm, 21, f, lone, rgb=f.rgb[:1, :1].copy(), depth=f.depth_m[:1, :1].copy(),
              intrinsics=one)  # fmt: skip
    blind = np.zeros_like(f.depth_m)
    assert not _send(ngm, 22, f, frames[3].T_W_C, depth=blind).duplicate
    st = ngm.status()
    assert st.keyframes == 4 and st.fields > fields  # the far keyframe made its own fields
    at_limit = np.repeat(probes, MAX_POINTS // len(probes) + 1, axis=0)[:MAX_POINTS]
    res = ngm.sdf(at_limit)
    assert res.sdf_m.shape == (MAX_POINTS,) and np.isfinite(res.sdf_m).all()
    with pytest.raises(NgmInvalidRequest, match="points"):
        ngm.sdf(np.zeros((MAX_POINTS + 1, 3), np.float32))
    ack = ngm.update_graph(3, {})
    assert ack.kind == "graph" and not ack.duplicate
    empty = ngm.mesh(0.1, bounds=((500.0, 500.0, 500.0), (500.5, 500.5, 500.5)), format="arrays")
    assert empty.num_faces == 0 and empty.num_vertices == 0
    view = ngm.render(f.T_W_C, f.intrinsics, 1, 1)
    assert view.depth_m.shape == (1, 1) and view.rgb.shape == (1, 1, 3)
    after = ngm.sdf(probes)  # the map where the first keyframes are did not change
    np.testing.assert_array_equal(after.observed, before.observed)
    np.testing.assert_allclose(after.sdf_m, before.sdf_m, atol=0.02)
