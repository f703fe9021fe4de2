"""Codec: round trips, golden bytes, hostile payloads and version checks."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from schema_samples import golden_path, keyframe, samples, to_hex

import ngm_schemas.codec as codec
from ngm_schemas import (
    ENCODING,
    MESSAGES,
    SCHEMA_VERSION,
    ErrorCode,
    ErrorReply,
    GraphUpdateMsg,
    KeyframeMsg,
    SchemaError,
    SdfReply,
    StatusRequest,
    UnsupportedVersionError,
    decode,
    encode,
)

SAMPLES = samples()


def test_samples_cover_every_message() -> None:
    assert set(SAMPLES) == set(MESSAGES)
    assert ENCODING == "application/msgpack"


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name: str) -> None:
    msg = SAMPLES[name]
    assert decode(encode(msg), type(msg)) == msg


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_golden_bytes(name: str) -> None:
    # A failure here is a wire change: regenerate with tests/schemas/schema_samples.py
    # only if it is intended, and bump SCHEMA_VERSION if old peers can't read it.
    path = golden_path(name)
    assert path.is_file(), f"missing golden file {path}"
    expected = bytes.fromhex(path.read_text(encoding="ascii").replace("\n", ""))
    assert to_hex(encode(SAMPLES[name])) == to_hex(expected)
    assert decode(expected, MESSAGES[name]) == SAMPLES[name]


def test_ndarray_travels_as_map_with_bin() -> None:
    obj = msgpack.unpackb(encode(SAMPLES["SdfRequest"]), raw=False)
    assert obj["schema_version"] == SCHEMA_VERSION
    assert set(obj["points"]) == {"dtype", "shape", "data"}
    assert obj["points"] == {"dtype": "<f4", "shape": [2, 3], "data": obj["points"]["data"]}
    assert isinstance(obj["points"]["data"], bytes)


def test_large_keyframe_round_trip() -> None:
    msg = keyframe(width=1200, height=680)
    out = decode(encode(msg), KeyframeMsg)
    assert out.rgb.shape == [680, 1200, 3]
    np.testing.assert_array_equal(out.rgb.to_numpy(), msg.rgb.to_numpy())
    np.testing.assert_array_equal(out.depth_m(), msg.depth_m())
    assert "bytes>" in repr(out)  # big arrays are summarised, not printed


def test_error_reply_code_round_trip() -> None:
    reply = decode(encode(SAMPLES["ErrorReply"]), ErrorReply)
    assert reply.code is ErrorCode.BUSY


@pytest.mark.parametrize("cut", [1, 10, 100])
def test_truncated_payload(cut: int) -> None:
    data = encode(SAMPLES["KeyframeMsg"])
    with pytest.raises(SchemaError, match="payload: not valid msgpack"):
        decode(data[:-cut], KeyframeMsg)


def test_trailing_garbage() -> None:
    with pytest.raises(SchemaError, match="payload: not valid msgpack"):
        decode(encode(SAMPLES["StatusRequest"]) + b"\x00", StatusRequest)


@given(st.binary(min_size=1, max_size=256))
@settings(max_examples=200, deadline=None)
def test_random_bytes_only_raise_schema_error(data: bytes) -> None:
    with contextlib.suppress(SchemaError):
        decode(data, KeyframeMsg)


@pytest.mark.parametrize("data", ["text", None, 17, [b"x"]])
def test_non_bytes(data: object) -> None:
    with pytest.raises(SchemaError, match="payload: expected bytes"):
        decode(data, StatusRequest)  # type: ignore[arg-type]


def test_empty_payload() -> None:
    with pytest.raises(SchemaError, match="payload: empty"):
        decode(b"", StatusRequest)
    assert decode(b"", StatusRequest, allow_empty=True) == StatusRequest()
    with pytest.raises(SchemaError, match="seq: Field required"):
        decode(b"", GraphUpdateMsg, allow_empty=True)


def test_not_a_map() -> None:
    with pytest.raises(SchemaError, match="expected a msgpack map, got list"):
        decode(msgpack.packb([1, 2]), StatusRequest)


def test_wrong_schema_version() -> None:
    data = msgpack.packb({"schema_version": SCHEMA_VERSION + 1, "bogus": b"\x00"})
    with pytest.raises(UnsupportedVersionError) as info:
        decode(data, KeyframeMsg)
    err = info.value
    assert isinstance(err, SchemaError)
    assert (err.field, err.got, err.supported) == ("schema_version", SCHEMA_VERSION + 1, 1)
    assert err.to_reply().code is ErrorCode.UNSUPPORTED_VERSION


@pytest.mark.parametrize(
    ("payload", "reason"), [({}, "missing"), ({"schema_version": "1"}, "expected an integer")]
)
def test_missing_or_bad_schema_version(payload: dict[str, object], reason: str) -> None:
    with pytest.raises(SchemaError, match=f"schema_version: {reason}") as info:
        decode(msgpack.packb(payload), StatusRequest)
    assert not isinstance(info.value, UnsupportedVersionError)


def test_ext_types_refused() -> None:
    data = msgpack.packb({"schema_version": 1, "x": msgpack.ExtType(5, b"abc")})
    with pytest.raises(SchemaError, match="not valid msgpack"):
        decode(data, StatusRequest)


def test_msgpack_limits(monkeypatch: pytest.MonkeyPatch) -> None:
    too_long = msgpack.packb({"schema_version": 1, "s": "x" * (codec.MAX_STR_LEN + 1)})
    with pytest.raises(SchemaError, match="not valid msgpack"):
        decode(too_long, StatusRequest)
    monkeypatch.setattr(codec, "MAX_PAYLOAD_BYTES", 16)
    with pytest.raises(SchemaError, match="exceed the limit of 16"):
        decode(encode(SAMPLES["FrameMsg"]), StatusRequest)


def test_unknown_field_named() -> None:
    data = msgpack.packb({"schema_version": 1, "surprise": 1})
    with pytest.raises(SchemaError, match="surprise: Extra inputs are not permitted"):
        decode(data, StatusRequest)


def test_schema_error_lists_every_problem() -> None:
    obj = SAMPLES["SdfReply"].model_dump()
    obj.update(map_version=-1, observed={"dtype": "<f4", "shape": [2], "data": bytes(8)})
    with pytest.raises(SchemaError) as info:
        decode(msgpack.packb(obj, use_bin_type=True), SdfReply)
    err = info.value
    assert {e["field"] for e in err.errors} == {"observed", "map_version"}
    assert "observed: expected dtype bool, got <f4" in str(err)
    reply = err.to_reply()
    assert reply.code is ErrorCode.INVALID_REQUEST
    assert reply.details["field"] == err.field
