"""NDArrayMsg packing and validation, ArraySpec constraints, and Pose4x4."""

from __future__ import annotations

from typing import Annotated, Any

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis.extra import numpy as hnp
from pydantic import ValidationError
from schema_samples import pose

from ngm_schemas import (
    ALLOWED_DTYPES,
    MAX_ARRAY_BYTES,
    ROTATION_TOL,
    ArraySpec,
    FrameMsg,
    GraphUpdateMsg,
    NDArrayMsg,
    SchemaError,
    WireModel,
    decode,
    encode,
    orthonormalize_pose,
    pose_from_numpy,
    pose_to_numpy,
    rotation_error,
)


def reject_array(obj: dict[str, Any]) -> SchemaError:
    """Decode ``obj`` as an NDArrayMsg payload and return the SchemaError."""
    with pytest.raises(SchemaError) as info:
        decode(msgpack.packb(obj, use_bin_type=True), NDArrayMsg)
    return info.value


@pytest.mark.parametrize("dtype", sorted(ALLOWED_DTYPES))
def test_every_allowed_dtype_round_trips(dtype: str) -> None:
    arr = np.arange(24).reshape(2, 3, 4).astype(dtype)
    msg = NDArrayMsg.from_numpy(arr)
    assert (msg.dtype, msg.shape) == (dtype, [2, 3, 4])
    out = msg.to_numpy()
    np.testing.assert_array_equal(out, arr)
    assert not out.flags.writeable


def test_big_endian_and_strided_become_little_endian_c_order() -> None:
    arr = np.arange(12, dtype=">f8").reshape(3, 4).T
    msg = NDArrayMsg.from_numpy(arr)
    assert msg.dtype == "<f8"
    assert msg.data == np.ascontiguousarray(arr, dtype="<f8").tobytes()
    np.testing.assert_array_equal(msg.to_numpy(), arr)


@given(hnp.arrays(hnp.scalar_dtypes().filter(lambda d: d.kind in "biuf"), hnp.array_shapes()))
def test_from_numpy_to_numpy_property(arr: np.ndarray) -> None:
    out = NDArrayMsg.from_numpy(arr).to_numpy()
    np.testing.assert_array_equal(out, arr)
    assert out.shape == arr.shape


def test_zero_size_array() -> None:
    assert NDArrayMsg.from_numpy(np.zeros((0, 3), np.float32)).to_numpy().shape == (0, 3)


@pytest.mark.parametrize("arr", [np.array([object()]), np.array(["a"]), np.zeros(2, complex)])
def test_unsupported_dtypes_never_packed(arr: np.ndarray) -> None:
    with pytest.raises(ValueError, match="cannot travel"):
        NDArrayMsg.from_numpy(arr)


def test_object_dtype_string_rejected() -> None:
    err = reject_array({"dtype": "|O", "shape": [1], "data": bytes(8)})
    assert (err.field, err.reason) == ("dtype", "unsupported dtype '|O'")


def test_data_length_must_match_shape() -> None:
    err = reject_array({"dtype": "<f4", "shape": [2, 3], "data": bytes(20)})
    assert err.field == "data"
    assert "20 bytes do not match shape (2, 3) of <f4 (24 bytes)" in err.reason


def test_huge_declared_shape_with_small_data_rejected_cheaply() -> None:
    err = reject_array({"dtype": "<f8", "shape": [2**40, 2**40, 2**40], "data": b"x"})
    assert err.field == "shape"
    assert "exceeds the limit of 268435456 bytes" in err.reason


def test_oversize_array_rejected() -> None:
    # One byte over the cap, declared; real data that large never needs allocating here.
    err = reject_array({"dtype": "|u1", "shape": [MAX_ARRAY_BYTES + 1], "data": b""})
    assert err.field == "shape"


def test_negative_dim_and_too_many_dims() -> None:
    assert reject_array({"dtype": "|u1", "shape": [-1], "data": b""}).field == "shape.0"
    err = reject_array({"dtype": "|u1", "shape": [1] * 5, "data": b"x"})
    assert err.field == "shape"
    assert "at most 4 items" in err.reason


class _Spec(WireModel):
    points: Annotated[
        NDArrayMsg, ArraySpec(dtypes=("<f4",), shape=(None, 3), finite=True, max_len=5)
    ]
    depth: Annotated[NDArrayMsg, ArraySpec(dtypes=("<f4", "<u2"), min_value=0.0)] | None = None
    small: Annotated[NDArrayMsg, ArraySpec(dtypes=("|u1",), max_elems=4)] | None = None


def _spec_error(**fields: Any) -> str:
    values = {"points": np.zeros((2, 3), np.float32), **fields}
    with pytest.raises(ValidationError) as info:
        _Spec(**values)
    (err,) = info.value.errors()
    return f"{'.'.join(map(str, err['loc']))}: {err['msg']}"


def test_spec_messages_name_field_and_rule() -> None:
    assert _spec_error(points=np.zeros((10, 2), np.float32)) == (
        "points: expected shape (N, 3), got (10, 2)"
    )
    assert _spec_error(points=np.zeros((2, 3))) == "points: expected dtype float32, got <f8"
    assert _spec_error(points=np.zeros((6, 3), np.float32)) == (
        "points: length 6 exceeds the maximum 5"
    )
    assert _spec_error(points=np.array([[0, np.inf, np.nan]], np.float32)) == (
        "points: contains 2 non-finite values (NaN or inf)"
    )
    assert _spec_error(depth=np.array([-1.0], np.float32)) == "depth: contains 1 values below 0.0"
    assert _spec_error(depth=np.zeros(2, np.int32)) == (
        "depth: expected dtype float32 or uint16, got <i4"
    )
    assert _spec_error(small=np.zeros(5, np.uint8)) == "small: 5 elements exceed the maximum 4"


def test_spec_accepts_uint_depth_without_value_checks() -> None:
    assert _Spec(points=np.zeros((1, 3), np.float32), depth=np.zeros(3, np.uint16)).depth


def test_spec_rejects_unknown_dtypes() -> None:
    with pytest.raises(ValueError, match="subset of ALLOWED_DTYPES"):
        ArraySpec(dtypes=("float32",))


def test_pose_accepts_numpy_and_lists() -> None:
    T = pose()
    msg = FrameMsg(frame_index=0, timestamp_s=0.0, T_W_C=T)
    assert pose_from_numpy(T) == msg.T_W_C
    np.testing.assert_array_equal(pose_to_numpy(msg.T_W_C), T)


def _pose_error(T: Any) -> SchemaError:
    obj = {"schema_version": 1, "frame_index": 0, "timestamp_s": 0.0, "T_W_C": T}
    with pytest.raises(SchemaError) as info:
        decode(msgpack.packb(obj), FrameMsg)
    return info.value


def test_pose_not_orthonormal() -> None:
    T = pose(0.0)
    T[0, 1] = 0.2
    err = _pose_error(T.tolist())
    assert str(err) == "T_W_C: rotation not orthonormal (error 0.2 > tolerance 1e-2)"


def _loosened(eps: float, seed: int = 0) -> np.ndarray:
    """``pose() R (I + E)`` with a random general ``E`` scaled to orthonormality error ``eps``."""
    E = np.random.default_rng(seed).uniform(-1.0, 1.0, (3, 3))
    E *= eps / np.abs(E + E.T).max()
    T = pose()
    T[:3, :3] = T[:3, :3] @ (np.eye(3) + E)
    return T


@pytest.mark.parametrize("eps", [4e-4, 9e-3])
def test_pose_within_rotation_tol_is_accepted_as_sent(eps: float) -> None:
    T = _loosened(eps)
    assert rotation_error(T) == pytest.approx(eps, rel=0.02)
    msg = decode(encode(FrameMsg(frame_index=0, timestamp_s=0.0, T_W_C=T)), FrameMsg)
    np.testing.assert_array_equal(pose_to_numpy(msg.T_W_C), T)  # kept as sent
    P = orthonormalize_pose(pose_to_numpy(msg.T_W_C))  # what the receiver uses
    assert rotation_error(P) < 1e-12 and np.linalg.det(P[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_array_equal(P[:3, 3], T[:3, 3])
    np.testing.assert_array_equal(P[3], [0.0, 0.0, 0.0, 1.0])


def test_pose_beyond_rotation_tol_names_the_error_and_tolerance() -> None:
    assert ROTATION_TOL == 1e-2
    T = _loosened(2e-2)
    err = _pose_error(T.tolist())
    assert err.field == "T_W_C"
    assert (
        err.reason == f"rotation not orthonormal (error {rotation_error(T):.3g} > tolerance 1e-2)"
    )


def test_graph_pose_beyond_rotation_tol_names_the_keyframe() -> None:
    good, bad = pose().tolist(), _loosened(2e-2).tolist()
    measured = f"error {rotation_error(np.array(bad)):.3g} > tolerance 1e-2"
    obj = {
        "schema_version": 1,
        "seq": 1,
        "poses": [{"keyframe_id": 3, "T_W_C": good}, {"keyframe_id": 17, "T_W_C": bad}],
    }
    with pytest.raises(SchemaError) as info:
        decode(msgpack.packb(obj), GraphUpdateMsg)
    assert str(info.value) == f"poses.1.T_W_C: rotation of keyframe 17 not orthonormal ({measured})"


def test_orthonormalize_pose_is_the_nearest_rotation() -> None:
    T = pose()
    S = np.array([[1.0, 2.0, 0.5], [2.0, -1.0, 0.3], [0.5, 0.3, 0.2]]) * 1e-3
    loose = T.copy()
    loose[:3, :3] = T[:3, :3] @ (np.eye(3) + S)  # symmetric: scale and shear, no rotation
    np.testing.assert_allclose(orthonormalize_pose(loose), T, atol=1e-5)
    np.testing.assert_allclose(orthonormalize_pose(T), T, atol=1e-15)


def test_pose_scaled_rotation() -> None:
    err = _pose_error((pose() * [[1.01], [1.01], [1.01], [1.0]]).tolist())
    assert err.field == "T_W_C"
    assert "not orthonormal" in err.reason


def test_pose_reflection() -> None:
    err = _pose_error(np.diag([1.0, 1.0, -1.0, 1.0]).tolist())
    assert err.field == "T_W_C"
    assert "det(R) = -1 <= 0" in err.reason


def test_pose_last_row() -> None:
    T = pose()
    T[3, 0] = 0.1
    assert _pose_error(T.tolist()).reason.startswith("last row must be [0, 0, 0, 1]")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_pose_non_finite(bad: float) -> None:
    T = pose()
    T[0, 3] = bad
    assert str(_pose_error(T.tolist())) == "T_W_C: pose contains non-finite values"


def test_pose_wrong_shape() -> None:
    assert _pose_error(pose()[:3].tolist()).field == "T_W_C"
    assert _pose_error([row[:3] for row in pose().tolist()]).field == "T_W_C.0"
