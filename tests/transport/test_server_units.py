"""Reply discipline, the error table and conversions, without an engine."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh

from ngm_schemas import (
    ENCODING,
    ErrorCode,
    ErrorReply,
    GraphUpdateMsg,
    KeyframeMsg,
    SchemaError,
    UnsupportedVersionError,
    decode,
    encode,
)
from ngm_service.core.errors import (
    Conflict,
    DeadlineExceeded,
    InvalidInput,
    NotReady,
    Overloaded,
    UnknownKeyframe,
)
from ngm_service.transport import convert
from ngm_service.transport.errors import code_of, to_error_reply
from ngm_service.transport.server import answer


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (InvalidInput("x"), ErrorCode.INVALID_REQUEST),
        (SchemaError("points: bad", field="points"), ErrorCode.INVALID_REQUEST),
        (UnsupportedVersionError(9, 1), ErrorCode.UNSUPPORTED_VERSION),
        (UnknownKeyframe("7"), ErrorCode.NOT_FOUND),
        (Conflict("seq"), ErrorCode.CONFLICT),
        (NotReady("no data dir"), ErrorCode.NOT_READY),
        (Overloaded("full"), ErrorCode.BUSY),
        (DeadlineExceeded("late"), ErrorCode.TIMEOUT),
        (ZeroDivisionError("bug"), ErrorCode.INTERNAL),
    ],
)
def test_every_domain_error_has_its_code(exc: Exception, code: ErrorCode) -> None:
    assert code_of(exc) is code
    assert to_error_reply(exc).code is code


def _local_session() -> zenoh.Session:
    # peer, no listen, no connect, scouting off: delivers to itself only (notes/zenoh.md §2)
    from ngm_service.transport.session import hermetic_config

    return zenoh.open(hermetic_config("peer"))


@pytest.mark.parametrize("fails", [False, True])
def test_every_query_gets_exactly_one_reply(fails: bool) -> None:
    def handler(payload: bytes) -> bytes:
        if fails:
            raise ZeroDivisionError("boom")
        return payload[::-1]

    s = _local_session()
    try:
        qbl = s.declare_queryable("ngm/t/q", zenoh.handlers.FifoChannel(4), complete=True)
        t = threading.Thread(target=lambda: answer(qbl.handler.recv(), handler, "ngm/t/q"))
        t.start()
        replies = list(s.get("ngm/t/q", payload=b"abc", timeout=5.0))
        t.join(5.0)
        assert len(replies) == 1
        if fails:
            err = replies[0].err
            assert str(err.encoding) == ENCODING
            assert decode(err.payload.to_bytes(), ErrorReply).code is ErrorCode.INTERNAL
        else:
            assert replies[0].ok.payload.to_bytes() == b"cba"
        qbl.undeclare()
    finally:
        s.close()


def test_keyframe_and_graph_convert_to_domain_types() -> None:
    rgb = np.zeros((4, 6, 3), np.uint8)
    depth = np.full((4, 6), 1500, np.uint16)
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    msg = KeyframeMsg(
        keyframe_id=3,
        timestamp_s=1.5,
        T_W_C=T,
        rgb=rgb,
        depth=depth,
        depth_scale=1000.0,
        intrinsics={"fx": 5.0, "fy": 5.0, "cx": 2.5, "cy": 1.5, "width": 6, "height": 4},
    )
    kf = convert.keyframe_from_wire(decode(encode(msg), KeyframeMsg))
    assert kf.depth_m.dtype == np.float32 and kf.depth_m.flags.writeable
    np.testing.assert_allclose(kf.depth_m, 1.5)
    np.testing.assert_allclose(kf.T_W_C, T)
    assert kf.intrinsics.width == 6
    upd = convert.graph_from_wire(
        GraphUpdateMsg(
            seq=2,
            poses=[{"keyframe_id": 3, "T_W_C": T}],
            removed=[1],
            edges=[{"from_id": 1, "to_id": 3, "kind": "loop"}],
        )
    )
    assert upd.seq == 2 and upd.removed == (1,) and upd.edges == ((1, 3, "loop"),)
    np.testing.assert_allclose(upd.poses_W_C[3], T)


def test_every_pose_is_re_orthonormalised_at_the_boundary() -> None:
    from ngm_schemas import FrameMsg, RenderRequest, rotation_error

    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    E = rng.uniform(-1.0, 1.0, (3, 3))
    T[:3, :3] += E * 4e-4 / np.abs(E + E.T).max()  # off orthonormal by 4e-4, as real files are
    assert rotation_error(T) > 3e-4
    K = {"fx": 5.0, "fy": 5.0, "cx": 2.5, "cy": 1.5, "width": 6, "height": 4}
    kf = convert.keyframe_from_wire(
        KeyframeMsg(
            keyframe_id=3,
            timestamp_s=0.0,
            T_W_C=T,
            rgb=np.zeros((4, 6, 3), np.uint8),
            depth=np.ones((4, 6), np.float32),
            intrinsics=K,
        )
    )
    upd = convert.graph_from_wire(GraphUpdateMsg(seq=1, poses=[{"keyframe_id": 3, "T_W_C": T}]))
    frame, _ = convert.frame_from_wire(FrameMsg(frame_index=0, timestamp_s=0.0, T_W_C=T))
    render, _ = convert.render_args_from_wire(RenderRequest(T_W_C=T, intrinsics=K))
    for P in (kf.T_W_C, upd.poses_W_C[3], frame, render):
        assert rotation_error(P) < 1e-12 and np.linalg.det(P[:3, :3]) > 0
        np.testing.assert_array_equal(P[:3, 3], T[:3, 3])
        np.testing.assert_allclose(P[:3, :3], T[:3, :3], atol=1e-3)
