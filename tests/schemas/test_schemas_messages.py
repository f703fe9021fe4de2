"""Validation rules of the messages: each bad value is rejected with the field named."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError
from schema_samples import keyframe, pose, samples

from ngm_schemas import (
    MAX_QUERY_POINTS,
    NDArrayMsg,
    SchemaError,
    WireMessage,
    decode,
)

SAMPLES = samples()


def arr(a: np.ndarray) -> dict[str, Any]:
    """The wire dict of an array."""
    return NDArrayMsg.from_numpy(a).model_dump()


def reject(name: str, **changes: Any) -> SchemaError:
    """Send sample ``name`` with ``changes`` over the wire; return the SchemaError raised."""
    obj = SAMPLES[name].model_dump()
    obj.update(changes)
    with pytest.raises(SchemaError) as info:
        decode(msgpack.packb(obj, use_bin_type=True), type(SAMPLES[name]))
    return info.value


def test_messages_are_frozen_and_closed() -> None:
    msg = SAMPLES["FrameMsg"]
    with pytest.raises(ValidationError):
        msg.frame_index = 3  # type: ignore[misc]
    with pytest.raises(ValidationError, match="Extra inputs"):
        type(msg)(**msg.model_dump(), extra=1)
    assert all(isinstance(m, WireMessage) for m in SAMPLES.values())


# --- KeyframeMsg -----------------------------------------------------------------------------


def test_keyframe_rgb_wrong_dtype() -> None:
    err = reject("KeyframeMsg", rgb=arr(np.zeros((3, 4, 3), np.float32)))
    assert str(err) == "rgb: expected dtype uint8, got <f4"


def test_keyframe_rgb_wrong_shape() -> None:
    err = reject("KeyframeMsg", rgb=arr(np.zeros((3, 4, 4), np.uint8)))
    assert str(err) == "rgb: expected shape (H, W, 3), got (3, 4, 4)"


def test_keyframe_image_intrinsics_mismatch() -> None:
    K = SAMPLES["KeyframeMsg"].intrinsics.model_dump() | {"width": 5}
    err = reject("KeyframeMsg", intrinsics=K)
    assert str(err) == "rgb: image is 4x3 but intrinsics say 5x3 (W x H)"


def test_keyframe_depth_rgb_mismatch() -> None:
    err = reject("KeyframeMsg", depth=arr(np.zeros((3, 5), np.uint16)))
    assert err.field == "depth"


def test_keyframe_image_too_large() -> None:
    K = SAMPLES["KeyframeMsg"].intrinsics.model_dump() | {"width": 1, "height": 4097}
    err = reject(
        "KeyframeMsg",
        intrinsics=K,
        rgb=arr(np.zeros((4097, 1, 3), np.uint8)),
        depth=arr(np.zeros((4097, 1), np.uint16)),
    )
    assert str(err) == "rgb: image 1x4097 exceeds 4096x4096"


def test_keyframe_uint16_depth_needs_scale() -> None:
    err = reject("KeyframeMsg", depth_scale=None)
    assert str(err) == "depth_scale: required when depth is uint16"


def test_keyframe_float_depth_forbids_scale() -> None:
    err = reject("KeyframeMsg", depth=arr(np.ones((3, 4), np.float32)))
    assert err.field == "depth_scale"


@pytest.mark.parametrize(("bad", "reason"), [(np.nan, "non-finite"), (-0.5, "below 0.0")])
def test_keyframe_float_depth_values(bad: float, reason: str) -> None:
    depth = np.ones((3, 4), np.float32)
    depth[1, 2] = bad
    err = reject("KeyframeMsg", depth=arr(depth), depth_scale=None)
    assert err.field == "depth"
    assert reason in err.reason


@pytest.mark.parametrize(
    ("field", "value"),
    [("keyframe_id", -1), ("timestamp_s", float("inf")), ("depth_scale", 0.0)],
)
def test_keyframe_scalars(field: str, value: Any) -> None:
    assert reject("KeyframeMsg", **{field: value}).field == field


@pytest.mark.parametrize(
    ("field", "value"), [("fx", 0.0), ("fy", -1.0), ("cx", float("nan")), ("width", 0)]
)
def test_intrinsics_bounds(field: str, value: Any) -> None:
    K = SAMPLES["KeyframeMsg"].intrinsics.model_dump() | {field: value}
    assert reject("KeyframeMsg", intrinsics=K).field == f"intrinsics.{field}"


def test_intrinsics_size_cap() -> None:
    K = SAMPLES["KeyframeMsg"].intrinsics.model_dump() | {"height": 8193}
    assert reject("KeyframeMsg", intrinsics=K).field == "intrinsics.height"


@pytest.mark.parametrize("scale", [1000.0, 5000.0, 6553.5])
def test_depth_m_from_uint16(scale: float) -> None:
    msg = keyframe(uint16=True, depth_scale=scale)
    expected = msg.depth.to_numpy().astype(np.float32) / np.float32(scale)
    out = msg.depth_m()
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, expected)
    assert keyframe().depth_m().dtype == np.float32


# --- GraphUpdateMsg ----------------------------------------------------------------------------


def test_graph_duplicate_pose_ids() -> None:
    poses = [{"keyframe_id": 1, "T_W_C": pose().tolist()}] * 2
    assert str(reject("GraphUpdateMsg", poses=poses)) == "poses: duplicate keyframe_id 1"


def test_graph_duplicate_removed_ids() -> None:
    assert reject("GraphUpdateMsg", removed=[5, 5]).field == "removed"


def test_graph_removed_overlaps_poses() -> None:
    err = reject("GraphUpdateMsg", removed=[2])
    assert str(err) == "removed: ids also in poses: [2]"


def test_graph_bad_nested_pose_and_edge() -> None:
    bad = pose()
    bad[:3, :3] *= 2
    poses = [{"keyframe_id": 1, "T_W_C": bad.tolist()}]
    assert reject("GraphUpdateMsg", poses=poses).field == "poses.0.T_W_C"
    edges = [{"from_id": 1, "to_id": 2, "kind": "magic"}]
    assert reject("GraphUpdateMsg", edges=edges).field == "edges.0.kind"


def test_graph_seq_non_negative() -> None:
    assert reject("GraphUpdateMsg", seq=-1).field == "seq"


# --- SDF -------------------------------------------------------------------------------------


def test_sdf_points_shape_dtype_and_nan() -> None:
    assert str(reject("SdfRequest", points=arr(np.zeros((10, 2), np.float32)))) == (
        "points: expected shape (N, 3), got (10, 2)"
    )
    assert reject("SdfRequest", points=arr(np.zeros((1, 3)))).reason == (
        "expected dtype float32, got <f8"
    )
    nan = np.zeros((4, 3), np.float32)
    nan[2, 1] = np.nan
    assert "non-finite" in reject("SdfRequest", points=arr(nan)).reason


def test_sdf_points_count_limits() -> None:
    assert "below the minimum 1" in reject("SdfRequest", points=arr(np.zeros((0, 3), "<f4"))).reason
    n = MAX_QUERY_POINTS + 1
    too_many = {"dtype": "<f4", "shape": [n, 3], "data": bytes(12 * n)}
    assert str(reject("SdfRequest", points=too_many)) == (
        f"points: length {n} exceeds the maximum {MAX_QUERY_POINTS}"
    )


def test_sdf_reply_row_mismatch() -> None:
    err = reject("SdfReply", grad=arr(np.zeros((3, 3), np.float32)))
    assert str(err) == "grad: has 3 rows but sdf_m has 2"


# --- Mesh ------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [0.001, 0.6, float("nan")])
def test_mesh_voxel_size_range(size: float) -> None:
    assert reject("MeshRequest", voxel_size_m=size).field == "voxel_size_m"


def test_mesh_bounds() -> None:
    assert str(reject("MeshRequest", bounds_max=None)) == "bounds_max: set both or neither"
    err = reject("MeshRequest", bounds_max=[1.0, -1.0, 1.0])
    assert err.field == "bounds_max"
    assert reject("MeshRequest", bounds_min=[0.0, 0.0]).field == "bounds_min"


def test_mesh_reply_payload_rules() -> None:
    assert str(reject("MeshReply", format="ply")) == "data: required when format is 'ply'"
    assert reject("MeshReply", data=b"ply").field == "data"
    assert reject("MeshReply", faces=None).field == "faces"
    assert reject("MeshReply", num_faces=2).field == "num_faces"
    assert reject("MeshReply", colors=arr(np.zeros((2, 3), np.uint8))).field == "colors"
    err = reject("MeshReply", faces=arr(np.array([[0, 1, 3]], np.int32)))
    assert str(err) == "faces: indices must lie in [0, 3)"


# --- Render ----------------------------------------------------------------------------------


def test_render_request_size_cap_and_outputs() -> None:
    K = SAMPLES["RenderRequest"].intrinsics.model_dump() | {"width": 2049}
    assert str(reject("RenderRequest", intrinsics=K)) == (
        "intrinsics: render size 2049x3 exceeds 2048x2048"
    )
    assert reject("RenderRequest", outputs=["rgb", "rgb"]).field == "outputs"
    assert reject("RenderRequest", outputs=["sdf"]).field == "outputs.0"
    assert reject("RenderRequest", outputs=[]).field == "outputs"


def test_render_reply_size_mismatch() -> None:
    err = reject("RenderReply", depth_m=arr(np.zeros((2, 4), np.float32)))
    assert str(err) == "depth_m: size (2, 4) differs from (3, 4)"


# --- Status, admin, events, errors -----------------------------------------------------------


@pytest.mark.parametrize("map_id", ["", "@admin", "Has-Caps", "a/b", "x" * 65])
def test_status_reply_map_id(map_id: str) -> None:
    assert reject("StatusReply", map_id=map_id).field == "map_id"


def test_status_reply_counters() -> None:
    assert reject("StatusReply", queue_depth={"sdf": -1}).field == "queue_depth.sdf"
    assert reject("StatusReply", uptime_s=-1.0).field == "uptime_s"


def test_ack_and_event_literals() -> None:
    assert reject("Ack", kind="frame").field == "kind"
    assert reject("MapEvent", kind="other").field == "kind"
    assert reject("MapEvent", fields_added=[-1]).field == "fields_added.0"


def test_error_reply_unknown_code() -> None:
    assert reject("ErrorReply", code="OOPS").field == "code"
