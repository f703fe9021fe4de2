"""Each wire error code maps to its client exception (a bare queryable plays the service)."""

from __future__ import annotations

import threading

import pytest
import zenoh

from ngm_client import (
    NgmBusy,
    NgmClient,
    NgmConflict,
    NgmError,
    NgmInvalidRequest,
    NgmNotFound,
    NgmNotReady,
    NgmServerError,
    NgmStorageFailed,
    NgmTimeout,
    NgmUnsupportedVersion,
)
from ngm_schemas import ENCODING, ErrorCode, ErrorReply, MapKeys, encode

EXPECTED = {
    ErrorCode.INVALID_REQUEST: NgmInvalidRequest,
    ErrorCode.UNSUPPORTED_VERSION: NgmUnsupportedVersion,
    ErrorCode.NOT_FOUND: NgmNotFound,
    ErrorCode.CONFLICT: NgmConflict,
    ErrorCode.NOT_READY: NgmNotReady,
    ErrorCode.BUSY: NgmBusy,
    ErrorCode.TIMEOUT: NgmTimeout,
    ErrorCode.STORAGE_FAILED: NgmStorageFailed,
    ErrorCode.UNAUTHORIZED: NgmServerError,
    ErrorCode.INTERNAL: NgmServerError,
}


def _service_token(server: zenoh.Session) -> object:
    """This stand-in answers as the map's service: its token names its session."""
    return server.liveliness().declare_token(MapKeys().service(str(server.zid())))


def test_every_error_code_has_its_exception(zclient) -> None:
    assert set(EXPECTED) == set(ErrorCode)
    server = zclient()
    codes = iter(list(EXPECTED))
    qbl = server.declare_queryable(MapKeys().status, zenoh.handlers.FifoChannel(4))
    token = _service_token(server)

    def serve() -> None:
        for code in EXPECTED:
            with qbl.handler.recv() as q:
                q.reply_err(
                    encode(ErrorReply(code=code, message=f"{code.value}!")), encoding=ENCODING
                )

    t = threading.Thread(target=serve)
    t.start()
    ngm = NgmClient(zclient())
    try:
        for code in codes:
            with pytest.raises(NgmError) as info:
                ngm.status(timeout_s=5.0)
            assert type(info.value) is EXPECTED[code]
            assert info.value.code is code and f"{code.value}!" in str(info.value)
    finally:
        t.join(10.0)
        qbl.undeclare()
        token.undeclare()


def test_zenoh_timeout_is_ngm_timeout(zclient) -> None:
    server = zclient()
    qbl = server.declare_queryable(MapKeys().status, zenoh.handlers.FifoChannel(4))
    token = _service_token(server)  # kept: a dropped token is undeclared
    ngm = NgmClient(zclient())
    with pytest.raises(NgmTimeout):  # the queryable holds the query and never answers
        ngm.status(timeout_s=0.3)
    with qbl.handler.recv():
        pass
    qbl.undeclare()
    token.undeclare()
