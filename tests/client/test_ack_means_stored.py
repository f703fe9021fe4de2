"""An ack means stored, and invalid arguments are refused at once with ``NgmInvalidRequest``
(issue 15's findings by hand): a keyframe of another image size than the map's is refused
before it is acknowledged, not acked and dropped; a render of size 0 and negative intrinsics
are refused by the client naming the field, not sent, not leaked as pydantic errors."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmInvalidRequest
from tests.hardening.load_probe import wait_for


@pytest.fixture
def ngm(make_service, zrouter: str) -> Any:
    make_service(engine={"mode": "continuous", "ack": "accepted"})
    client = NgmClient.connect(zrouter, timeout_s=30.0)
    client.wait_until_ready(30.0)
    yield client
    client.close()


def test_a_keyframe_of_another_size_is_refused_before_the_ack(ngm, frames) -> None:
    f = frames[0]
    assert not ngm.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C).duplicate
    big = {"fx": 2 * f.intrinsics.fx, "fy": 2 * f.intrinsics.fy, "cx": 63.5, "cy": 47.5}
    big |= {"width": 128, "height": 96}
    rgb, depth = np.zeros((96, 128, 3), np.uint8), np.full((96, 128), 1.5, np.float32)
    with pytest.raises(NgmInvalidRequest, match=r"depth_m: image size 96x128 .* \(48x64\)"):
        ngm.add_keyframe(1, rgb, depth, big, f.T_W_C)
    g = frames[1]
    assert not ngm.add_keyframe(2, g.rgb, g.depth_m, g.intrinsics, g.T_W_C).duplicate
    wait_for(
        lambda: ngm.status().keyframes == 2, 20.0, "the keyframes to be stored"
    )  # 0 and 2 stored, 1 never acknowledged
    time.sleep(0.3)
    assert ngm.status().keyframes == 2
    ngm.reset()  # a reset map takes a new resolution
    wait_for(lambda: ngm.status().keyframes == 0, 20.0, "the reset")
    assert not ngm.add_keyframe(3, rgb, depth, big, f.T_W_C).duplicate
    wait_for(lambda: ngm.status().keyframes == 1, 20.0, "the keyframes to be stored")


def test_degenerate_render_is_refused_at_once(ngm, frames) -> None:
    f = frames[0]
    ngm.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    t0 = time.monotonic()
    for w, h, name in ((0, 0, "width"), (16, 0, "height"), (-4, 12, "width")):
        with pytest.raises(NgmInvalidRequest, match=f"{name}: must be >= 1"):
            ngm.render(f.T_W_C, f.intrinsics, w, h)
    assert time.monotonic() - t0 < 1.0  # refused at once, nothing sent
    view = ngm.render(f.T_W_C, f.intrinsics, 16, 12)  # the service still serves
    assert view.depth_m.shape == (12, 16)


def test_client_validation_raises_ngm_invalid_request(ngm, frames) -> None:
    f = frames[0]
    bad = {"fx": -525.0, "fy": 525.0, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}
    with pytest.raises(NgmInvalidRequest, match="fx"):
        ngm.add_keyframe(1, f.rgb, f.depth_m, bad, f.T_W_C)
    with pytest.raises(NgmInvalidRequest, match="fx"):
        ngm.render(f.T_W_C, bad, 16, 12)
    with pytest.raises(NgmInvalidRequest, match="missing cy"):
        ngm.render(f.T_W_C, {k: v for k, v in bad.items() if k != "cy"}, 16, 12)
    with pytest.raises(NgmInvalidRequest, match="writer_id"):
        NgmClient(ngm.session, writer_id="no spaces/slashes")
