"""Ingest messages from a SLAM front-end: keyframes, pose-graph updates and tracking frames."""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ._base import FiniteFloat, NonNegInt, WireMessage, WireModel, field_error
from .arrays import ArraySpec, NDArrayMsg
from .camera import IntrinsicsMsg
from .pose import Pose4x4

__all__ = [
    "MAX_GRAPH_EDGES",
    "MAX_GRAPH_POSES",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE",
    "WRITER_ID_PATTERN",
    "FrameMsg",
    "GraphEdgeMsg",
    "GraphUpdateMsg",
    "KeyframeMsg",
    "KeyframePose",
]

WRITER_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
"""A front-end's writer id (``NgmClient`` sends its Zenoh session id); a key chunk of the
writer's liveliness token ``ngm/<map>/writer/<writer_id>``."""

WriterId = Annotated[str, Field(pattern=WRITER_ID_PATTERN)]

MAX_IMAGE_SIDE = 4096
"""Largest keyframe width or height, pixels."""

MAX_IMAGE_PIXELS = 4096 * 3072
"""Most pixels of a keyframe (12.6 MP; 4K UHD is 8.3 MP): with float32 depth the largest
keyframe is then 84 MiB, which bounds the message size a service's router accepts."""

MAX_GRAPH_POSES = 100_000
"""Most poses (and most removed ids) in one graph update."""

MAX_GRAPH_EDGES = 200_000
"""Most edges in one graph update."""

RGBImage = Annotated[NDArrayMsg, ArraySpec(dtypes=("|u1",), shape=("H", "W", 3))]
DepthImage = Annotated[
    NDArrayMsg, ArraySpec(dtypes=("<f4", "<u2"), shape=("H", "W"), finite=True, min_value=0.0)
]


class KeyframeMsg(WireMessage):
    """An RGB-D keyframe with its current pose estimate; acknowledged, idempotent by id."""

    OMIT_IF_NONE: ClassVar[tuple[str, ...]] = ("writer_id",)

    keyframe_id: NonNegInt
    """Front-end keyframe id; resending the same id is a no-op (``Ack.duplicate``)."""

    timestamp_s: FiniteFloat
    """Capture time, seconds (front-end clock)."""

    T_W_C: Pose4x4
    """Camera-to-world pose of the keyframe. Its rotation must be orthonormal within
    ``ROTATION_TOL`` (1e-2, ``max|RᵀR − I|``); the service re-orthonormalises it (nearest
    rotation, translation kept) and refuses a worse one with ``INVALID_REQUEST`` naming the
    field, the error and the tolerance."""

    intrinsics: IntrinsicsMsg
    """Camera intrinsics; ``width``/``height`` must match the images."""

    rgb: RGBImage
    """Colour image, uint8 RGB, shape ``[H, W, 3]``."""

    depth: DepthImage
    """Z-depth, ``[H, W]``: float32 metres, or uint16 in ``depth_scale`` units; 0 = missing."""

    depth_scale: Annotated[float, Field(gt=0.0, allow_inf_nan=False)] | None = None
    """Depth units per metre (1000, 5000, 6553.5, ...); required iff ``depth`` is uint16."""

    writer_id: WriterId | None = None
    """Who sends it: one writer per map holds a lease; another one's keyframes are refused
    with CONFLICT (docs/protocol.md, "One writer"). None counts as the writer ``anonymous``."""

    @model_validator(mode="after")
    def _check_images(self) -> KeyframeMsg:
        H, W = self.rgb.shape[0], self.rgb.shape[1]
        if H > MAX_IMAGE_SIDE or W > MAX_IMAGE_SIDE:
            raise field_error("rgb", f"image {W}x{H} exceeds {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE}")
        if H * W > MAX_IMAGE_PIXELS:
            raise field_error(
                "rgb", f"image {W}x{H} has more than {MAX_IMAGE_PIXELS} pixels (4096x3072)"
            )
        K = self.intrinsics
        if (K.height, K.width) != (H, W):
            raise field_error(
                "rgb", f"image is {W}x{H} but intrinsics say {K.width}x{K.height} (W x H)"
            )
        if tuple(self.depth.shape) != (H, W):
            raise field_error("depth", f"shape {tuple(self.depth.shape)} != rgb size {(H, W)}")
        if self.depth.dtype == "<u2" and self.depth_scale is None:
            raise field_error("depth_scale", "required when depth is uint16")
        if self.depth.dtype == "<f4" and self.depth_scale is not None:
            raise field_error("depth_scale", "must be null when depth is float32 metres")
        return self

    def depth_m(self) -> np.ndarray[Any, Any]:
        """Depth in metres as float32 ``[H, W]`` (0 = missing).

        Returns:
            For float32 depth a read-only view of the payload; for uint16 a new array.
        """
        depth = self.depth.to_numpy()
        if self.depth_scale is None:
            return depth
        return depth.astype(np.float32) / np.float32(self.depth_scale)


class KeyframePose(WireModel):
    """The optimised pose of one keyframe."""

    keyframe_id: NonNegInt
    """Keyframe id, as sent in ``KeyframeMsg``."""

    T_W_C: Pose4x4
    """New camera-to-world pose. Its rotation must be orthonormal within ``ROTATION_TOL``
    (1e-2, ``max|RᵀR − I|``); the service re-orthonormalises it (nearest rotation, translation
    kept) and refuses a worse one with ``INVALID_REQUEST`` naming the field, the keyframe id,
    the error and the tolerance."""


class GraphEdgeMsg(WireModel):
    """A pose-graph edge between two keyframes (informational)."""

    from_id: NonNegInt
    """Keyframe id of one end."""

    to_id: NonNegInt
    """Keyframe id of the other end."""

    kind: Literal["odometry", "loop", "covisibility"] = "odometry"
    """What the edge came from."""


class GraphUpdateMsg(WireMessage):
    """A pose-graph update (e.g. after a loop closure); acknowledged, deduplicated by ``seq``."""

    OMIT_IF_NONE: ClassVar[tuple[str, ...]] = ("writer_id",)

    seq: NonNegInt
    """Monotonic update number; an older or repeated ``seq`` is not applied twice."""

    poses: list[KeyframePose] = Field(max_length=MAX_GRAPH_POSES)
    """New poses; keyframe ids are unique."""

    removed: list[NonNegInt] = Field(default=[], max_length=MAX_GRAPH_POSES)
    """Ids of keyframes dropped from the graph; unique and not in ``poses``."""

    edges: list[GraphEdgeMsg] = Field(default=[], max_length=MAX_GRAPH_EDGES)
    """Optional edges of the graph."""

    writer_id: WriterId | None = None
    """Who sends it (as ``KeyframeMsg.writer_id``): another writer's updates get CONFLICT."""

    @model_validator(mode="after")
    def _check_ids(self) -> GraphUpdateMsg:
        seen: set[int] = set()
        for pose in self.poses:
            if pose.keyframe_id in seen:
                raise field_error("poses", f"duplicate keyframe_id {pose.keyframe_id}")
            seen.add(pose.keyframe_id)
        if len(set(self.removed)) != len(self.removed):
            raise field_error("removed", "duplicate keyframe ids")
        both = seen.intersection(self.removed)
        if both:
            raise field_error("removed", f"ids also in poses: {sorted(both)[:10]}")
        return self


class FrameMsg(WireMessage):
    """The tracking pose of the current frame (best-effort put, for viewers)."""

    frame_index: NonNegInt
    """Front-end frame counter."""

    timestamp_s: FiniteFloat
    """Capture time, seconds (front-end clock)."""

    T_W_C: Pose4x4
    """Camera-to-world pose of the frame; rotation orthonormal within ``ROTATION_TOL`` (1e-2),
    re-orthonormalised by the service; a worse pose is dropped (best effort, logged)."""
