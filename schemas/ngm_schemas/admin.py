"""Administrative requests and the acknowledgement shared by ingest and admin."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ._base import NonNegInt, WireMessage

__all__ = ["Ack", "AdminRequest"]


class AdminRequest(WireMessage):
    """Payload of ``admin/save`` and ``admin/reset``; the key says which operation.

    Like ``StatusRequest``, it may be sent as an empty payload.
    """


class Ack(WireMessage):
    """Positive reply to an ingest or admin request."""

    kind: Literal["keyframe", "graph", "save", "reset"]
    """What is being acknowledged."""

    id: NonNegInt | None = None
    """The keyframe id or graph ``seq`` acknowledged; null for admin operations."""

    duplicate: bool = False
    """The request had already been applied (same keyframe id or seq); nothing changed."""

    map_version: NonNegInt
    """Map version after the request."""

    detail: str = Field(default="", max_length=4096)
    """Optional human-readable note (e.g. the checkpoint's file name after a save)."""
