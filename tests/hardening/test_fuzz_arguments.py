"""Fuzz of the client API's arguments: every numeric field negative, zero, huge or not finite,
sizes 0 and mismatched, against a real service.

The oracle holds for every call: it either raises ``NgmInvalidRequest`` within 2 s (nothing
else: no pydantic or numpy error leaks, no other code), or succeeds with a result of the shape
asked for; an acknowledged keyframe is stored (an ack means stored); and the service keeps
answering. It would have found the three faults of issue 15: a keyframe of another size acked
then dropped, ``render(..., 0, 0)`` rendering the camera's full size, pydantic errors leaking
from intrinsics.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmInvalidRequest

BAD_NUMBERS = (-1.0, 0.0, 1e30, float("nan"), float("inf"), -float("inf"))
BAD_SIZES = (-1, 0, 10**7)


@pytest.fixture
def ngm(make_service, zrouter: str, frames: list[Any]) -> Any:
    make_service(engine={"mode": "continuous", "ack": "accepted"})
    client = NgmClient.connect(zrouter, timeout_s=30.0)
    client.wait_until_ready(30.0)
    f = frames[0]
    client.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    deadline = time.monotonic() + 20
    while client.status().keyframes < 1:  # acked on accept: wait until it is applied
        assert time.monotonic() < deadline
        time.sleep(0.05)
    yield client
    client.close()


def _intr(frame: Any, **change: Any) -> dict[str, Any]:
    K = frame.intrinsics
    out = {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height}
    return out | change


def _call(fn: Callable[[], Any]) -> Any:
    """Run one fuzzed call: its result, or None when refused with NgmInvalidRequest in time."""
    t0 = time.monotonic()
    try:
        return fn()
    except NgmInvalidRequest:
        assert time.monotonic() - t0 < 2.0, "a refusal must come at once"
        return None


def test_keyframe_arguments(ngm: NgmClient, frames: list[Any]) -> None:
    f = frames[1]
    stored = ngm.status().keyframes
    kid = 100
    cases: list[tuple[dict, Any, Any]] = []
    for field in ("fx", "fy", "cx", "cy"):
        cases += [(_intr(f, **{field: v}), f.rgb, f.depth_m) for v in BAD_NUMBERS]
    for field in ("width", "height"):
        cases += [(_intr(f, **{field: v}), f.rgb, f.depth_m) for v in BAD_SIZES]
    cases.append((_intr(f), f.rgb[:-1], f.depth_m))  # colour and depth of other sizes
    cases.append((_intr(f, width=32, height=24), f.rgb[::2, ::2].copy(), f.depth_m[::2, ::2]))
    cases.append((_intr(f), f.rgb, np.full_like(f.depth_m, -1.0)))  # negative depth
    cases.append((_intr(f), f.rgb, np.full_like(f.depth_m, np.nan)))
    cases.append((_intr(f), f.rgb, np.full_like(f.depth_m, 1e30)))
    for intr, rgb, depth in cases:
        kid += 1
        ack = _call(lambda i=intr, r=rgb, d=depth, k=kid: ngm.add_keyframe(k, r, d, i, f.T_W_C))
        if ack is not None:  # accepted: then it is stored, once
            assert not ack.duplicate
            stored += 1
    deadline = time.monotonic() + 20
    while ngm.status().keyframes != stored:
        assert time.monotonic() < deadline, (ngm.status().keyframes, stored)
        time.sleep(0.05)
    time.sleep(0.3)
    assert ngm.status().keyframes == stored  # every ack stored, nothing more


def test_query_arguments(ngm: NgmClient, frames: list[Any]) -> None:
    f = frames[0]
    for v in BAD_NUMBERS[3:]:
        assert _call(lambda v=v: ngm.sdf(np.array([[0.0, v, 1.0]]))) is None
    assert _call(lambda: ngm.sdf(np.zeros((4, 2)))) is None
    for w in (*BAD_SIZES, 1, 7):
        for h in (*BAD_SIZES, 1, 5):
            view = _call(lambda w=w, h=h: ngm.render(f.T_W_C, f.intrinsics, w, h))
            if view is not None:
                assert view.depth_m.shape == (h, w) and view.rgb.shape == (h, w, 3)
    for field in ("fx", "fy", "cx", "cy"):
        for v in BAD_NUMBERS:
            view = _call(lambda fl=field, v=v: ngm.render(f.T_W_C, _intr(f, **{fl: v}), 8, 6))
            assert view is None or view.depth_m.shape == (6, 8)
    for voxel in BAD_NUMBERS:
        mesh = _call(lambda v=voxel: ngm.mesh(v, format="arrays"))
        assert mesh is None or mesh.num_faces == len(mesh.faces)
    inverted = ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    mesh = _call(lambda: ngm.mesh(0.1, bounds=inverted, format="arrays"))
    assert mesh is None or mesh.num_faces == 0
    for seq in (-1, 2**63):
        assert _call(lambda s=seq: ngm.update_graph(s, {0: f.T_W_C})) is None or seq >= 0
    assert ngm.status().keyframes >= 1  # still serving
