"""NGM wire contract: pydantic message models, the msgpack codec and key expressions.

Depends on pydantic, msgpack, numpy and the standard library only (never torch or zenoh), so
that front-ends and planners can use it without the service.
"""

from ._base import SCHEMA_VERSION, FiniteFloat, NonNegFloat, NonNegInt, WireMessage, WireModel
from .admin import Ack, AdminRequest
from .arrays import ALLOWED_DTYPES, MAX_ARRAY_BYTES, MAX_NDIM, ArraySpec, NDArrayMsg
from .camera import MAX_INTRINSICS_SIDE, IntrinsicsMsg
from .codec import (
    ENCODING,
    MAX_LIST_LEN,
    MAX_MAP_LEN,
    MAX_PAYLOAD_BYTES,
    MAX_STR_LEN,
    decode,
    encode,
    schema_error_from,
)
from .errors import ErrorCode, ErrorReply, SchemaError, UnsupportedVersionError
from .ingest import (
    MAX_GRAPH_EDGES,
    MAX_GRAPH_POSES,
    MAX_IMAGE_PIXELS,
    MAX_IMAGE_SIDE,
    WRITER_ID_PATTERN,
    FrameMsg,
    GraphEdgeMsg,
    GraphUpdateMsg,
    KeyframeMsg,
    KeyframePose,
)
from .keys import DEFAULT_MAP_ID, MAP_ID_PATTERN, MapId, MapKeys, validate_map_id
from .messages import MESSAGES
from .pose import (
    LAST_ROW_TOL,
    MAX_TRANSLATION_M,
    ROTATION_TOL,
    Pose4x4,
    orthonormalize_pose,
    pose_from_numpy,
    pose_to_numpy,
    rotation_error,
)
from .queries import (
    MAX_QUERY_POINTS,
    MAX_RENDER_SIDE,
    MeshReply,
    MeshRequest,
    RenderReply,
    RenderRequest,
    SdfReply,
    SdfRequest,
)
from .status import MapEvent, StatusReply, StatusRequest

__all__ = [
    "ALLOWED_DTYPES",
    "DEFAULT_MAP_ID",
    "ENCODING",
    "LAST_ROW_TOL",
    "MAP_ID_PATTERN",
    "MAX_ARRAY_BYTES",
    "MAX_GRAPH_EDGES",
    "MAX_GRAPH_POSES",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE",
    "MAX_INTRINSICS_SIDE",
    "MAX_LIST_LEN",
    "MAX_MAP_LEN",
    "MAX_NDIM",
    "MAX_PAYLOAD_BYTES",
    "MAX_QUERY_POINTS",
    "MAX_RENDER_SIDE",
    "MAX_STR_LEN",
    "MAX_TRANSLATION_M",
    "MESSAGES",
    "ROTATION_TOL",
    "SCHEMA_VERSION",
    "WRITER_ID_PATTERN",
    "Ack",
    "AdminRequest",
    "ArraySpec",
    "ErrorCode",
    "ErrorReply",
    "FiniteFloat",
    "FrameMsg",
    "GraphEdgeMsg",
    "GraphUpdateMsg",
    "IntrinsicsMsg",
    "KeyframeMsg",
    "KeyframePose",
    "MapEvent",
    "MapId",
    "MapKeys",
    "MeshReply",
    "MeshRequest",
    "NDArrayMsg",
    "NonNegFloat",
    "NonNegInt",
    "Pose4x4",
    "RenderReply",
    "RenderRequest",
    "SchemaError",
    "SdfReply",
    "SdfRequest",
    "StatusReply",
    "StatusRequest",
    "UnsupportedVersionError",
    "WireMessage",
    "WireModel",
    "decode",
    "encode",
    "orthonormalize_pose",
    "pose_from_numpy",
    "pose_to_numpy",
    "rotation_error",
    "schema_error_from",
    "validate_map_id",
]
