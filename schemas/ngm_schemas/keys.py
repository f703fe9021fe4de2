"""Zenoh key expressions of one map (DESIGN.md §3): ``ngm/<map_id>/...``."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Annotated

from pydantic import Field

__all__ = ["DEFAULT_MAP_ID", "MAP_ID_PATTERN", "MapId", "MapKeys", "validate_map_id"]

DEFAULT_MAP_ID = "default"
"""Map id used when none is configured."""

MAP_ID_PATTERN = r"^[a-z0-9_-]{1,64}$"
"""Allowed map ids: one key chunk of lower-case letters, digits, ``_`` and ``-``.

This also rules out a leading ``@``, which would make the chunk verbatim in Zenoh.
"""

_MAP_ID_RE = re.compile(MAP_ID_PATTERN)

MapId = Annotated[str, Field(pattern=MAP_ID_PATTERN)]
"""A validated map id, as a pydantic field type."""


def validate_map_id(map_id: str) -> str:
    """Check that ``map_id`` is a safe single key chunk.

    Args:
        map_id: Candidate map id.

    Returns:
        ``map_id`` unchanged.

    Raises:
        ValueError: If it does not match ``MAP_ID_PATTERN``.
    """
    if not isinstance(map_id, str) or _MAP_ID_RE.fullmatch(map_id) is None:
        raise ValueError(f"map_id must match [a-z0-9_-]{{1,64}}, got {map_id!r}")
    return map_id


@dataclass(frozen=True)
class MapKeys:
    """The key expressions of one map.

    Attributes:
        map_id: The map id, validated on construction.
    """

    map_id: str = DEFAULT_MAP_ID

    def __post_init__(self) -> None:
        validate_map_id(self.map_id)

    @property
    def prefix(self) -> str:
        """``ngm/<m>``, the root of every key of this map."""
        return f"ngm/{self.map_id}"

    @property
    def keyframe(self) -> str:
        """Query: ``KeyframeMsg`` → ``Ack``."""
        return f"{self.prefix}/keyframe"

    @property
    def graph(self) -> str:
        """Query: ``GraphUpdateMsg`` → ``Ack``."""
        return f"{self.prefix}/graph"

    @property
    def frame(self) -> str:
        """Put: ``FrameMsg`` (best effort)."""
        return f"{self.prefix}/frame"

    @property
    def sdf(self) -> str:
        """Query: ``SdfRequest`` → ``SdfReply``."""
        return f"{self.prefix}/query/sdf"

    @property
    def mesh(self) -> str:
        """Query: ``MeshRequest`` → ``MeshReply``."""
        return f"{self.prefix}/query/mesh"

    @property
    def render(self) -> str:
        """Query: ``RenderRequest`` → ``RenderReply``."""
        return f"{self.prefix}/query/render"

    @property
    def status(self) -> str:
        """Query: ``StatusRequest`` (or empty) → ``StatusReply``."""
        return f"{self.prefix}/status"

    @property
    def save(self) -> str:
        """Query: ``AdminRequest`` → ``Ack``."""
        return f"{self.prefix}/admin/save"

    @property
    def reset(self) -> str:
        """Query: ``AdminRequest`` → ``Ack``."""
        return f"{self.prefix}/admin/reset"

    @property
    def events(self) -> str:
        """Put: ``MapEvent``."""
        return f"{self.prefix}/events"

    @property
    def alive(self) -> str:
        """Liveliness token, present while the service is up."""
        return f"{self.prefix}/alive"

    @property
    def services(self) -> str:
        """Liveliness tokens ``service(session_id)``: clients accept replies from that session
        only."""
        return f"{self.prefix}/svc/*"

    def service(self, session_id: str) -> str:
        """Liveliness token of the map's service, named by its Zenoh session id."""
        return f"{self.prefix}/svc/{session_id}"

    @property
    def writers(self) -> str:
        """Liveliness tokens of the front-ends writing this map (``writer(id)``)."""
        return f"{self.prefix}/writer/*"

    def writer(self, writer_id: str) -> str:
        """Liveliness token of one writer, declared while its session is open."""
        return f"{self.prefix}/writer/{writer_id}"
