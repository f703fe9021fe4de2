"""The largest payload each key takes, checked before the payload is copied or decoded.

Zenoh's router takes messages up to ``session.MAX_MESSAGE_BYTES`` (the largest keyframe);
a smaller key gets a smaller bound here, so a junk status query of 100 MiB is refused with
INVALID_REQUEST at the door instead of being copied and parsed.
"""

from __future__ import annotations

from ngm_schemas import MAX_IMAGE_PIXELS, MAX_QUERY_POINTS

_MSGPACK_SLACK = 1 << 20
"""Room for the message's own fields around its arrays."""

KEYFRAME_MAX_BYTES = MAX_IMAGE_PIXELS * (3 + 4) + _MSGPACK_SLACK
"""The largest keyframe (4096x3072): uint8 RGB plus float32 depth, 85 MiB."""

SDF_MAX_BYTES = MAX_QUERY_POINTS * 3 * 4 + _MSGPACK_SLACK
"""The most points a query may hold, float32."""

GRAPH_MAX_BYTES = 64 << 20
"""100,000 poses and 200,000 edges."""

SMALL_MAX_BYTES = 1 << 20
"""Mesh, render, status and admin requests (a pose, intrinsics, a few numbers)."""

_BY_ENDPOINT = {"keyframe": KEYFRAME_MAX_BYTES, "sdf": SDF_MAX_BYTES, "graph": GRAPH_MAX_BYTES}


def payload_limit(key: str) -> int:
    """The largest payload, bytes, that the endpoint ``key`` (``ngm/<m>/...``) takes."""
    return _BY_ENDPOINT.get(key.rsplit("/", 1)[-1], SMALL_MAX_BYTES)
