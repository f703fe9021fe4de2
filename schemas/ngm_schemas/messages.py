"""Registry of the top-level messages: every payload that travels on its own under a key."""

from __future__ import annotations

from ._base import WireMessage
from .admin import Ack, AdminRequest
from .errors import ErrorReply
from .ingest import FrameMsg, GraphUpdateMsg, KeyframeMsg
from .queries import MeshReply, MeshRequest, RenderReply, RenderRequest, SdfReply, SdfRequest
from .status import MapEvent, StatusReply, StatusRequest

__all__ = [
    "MESSAGES",
    "Ack",
    "AdminRequest",
    "ErrorReply",
    "FrameMsg",
    "GraphUpdateMsg",
    "KeyframeMsg",
    "MapEvent",
    "MeshReply",
    "MeshRequest",
    "RenderReply",
    "RenderRequest",
    "SdfReply",
    "SdfRequest",
    "StatusReply",
    "StatusRequest",
]

MESSAGES: dict[str, type[WireMessage]] = {
    cls.__name__: cls
    for cls in (
        KeyframeMsg,
        GraphUpdateMsg,
        FrameMsg,
        SdfRequest,
        SdfReply,
        MeshRequest,
        MeshReply,
        RenderRequest,
        RenderReply,
        StatusRequest,
        StatusReply,
        AdminRequest,
        Ack,
        ErrorReply,
        MapEvent,
    )
}
"""Every top-level message class by name (the JSON Schema files are named after these)."""
