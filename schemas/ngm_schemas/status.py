"""Service state: the status query and its reply, and map-change events."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from ._base import FiniteFloat, NonNegFloat, NonNegInt, WireMessage
from .keys import MapId

__all__ = ["MapEvent", "StatusReply", "StatusRequest"]


class StatusRequest(WireMessage):
    """Ask for the service's status.

    A status query may also carry an empty payload; the service then treats it as
    ``StatusRequest()`` (``decode(payload, StatusRequest, allow_empty=True)``).
    """


class StatusReply(WireMessage):
    """A snapshot of the service's state."""

    map_id: MapId
    """Map this service instance serves."""

    service_version: str = Field(max_length=64)
    """Version of the service package."""

    ready: bool
    """The service accepts keyframes and answers queries: map loaded, engine running. It may
    still be ``warming`` (slower until its kernels are compiled)."""

    warming: bool = False
    """Kernels still compile in the background (a first start, or a new cache): everything
    works meanwhile, slower (training eager, queries on the torch path)."""

    warming_kernels: list[Annotated[str, Field(max_length=128)]] = Field(default=[], max_length=16)
    """Names of the kernels that still compile, e.g. ``"numba query kernels"``."""

    warming_s_left: NonNegFloat | None = None
    """Estimated seconds until full speed, from the last warm-up with this kernel cache (None:
    not known)."""

    device: str = Field(max_length=64)
    """Compute device, e.g. ``"cuda:0"`` or ``"cpu"``."""

    profile: str = Field(max_length=64)
    """Settings profile in use, e.g. ``"paper"`` or ``"cpu"``."""

    mode: str = Field(max_length=64)
    """Operating mode of the engine (service-defined, e.g. ``"mapping"``)."""

    keyframes: NonNegInt
    """Keyframes in the store."""

    fields: NonNegInt
    """Neural fields in the map."""

    iterations: NonNegInt
    """Training iterations run so far."""

    iterations_per_s: NonNegFloat
    """Recent training rate."""

    points_per_s: NonNegFloat
    """Recent SDF query throughput."""

    map_version: NonNegInt
    """Current map version (bumped by every change visible to queries)."""

    queue_depth: dict[str, NonNegInt] = {}
    """Items waiting per queue, e.g. ``{"keyframe": 0, "sdf": 2}``."""

    memory: dict[str, FiniteFloat] = {}
    """Memory use in MB, e.g. ``{"gpu_allocated": 812.0, "rss": 2100.5}``."""

    uptime_s: NonNegFloat
    """Seconds since the service started."""

    last_graph_seq: NonNegInt | None = None
    """``seq`` of the last applied graph update, if any."""

    field_steps_min: NonNegInt = 0
    """Fewest training steps any field has had (0 without fields, or from an older service)."""

    field_steps_median: NonNegFloat = 0.0
    """Median training steps per field (0 without fields, or from an older service)."""

    warnings: list[Annotated[str, Field(max_length=1024)]] = Field(default=[], max_length=100)
    """Current warnings for operators."""


class MapEvent(WireMessage):
    """Published on ``events`` whenever the map changes, for viewers and caches."""

    map_version: NonNegInt
    """Map version after the change."""

    kind: Literal["keyframe", "graph", "reset", "snapshot"]
    """What changed the map."""

    fields_added: list[NonNegInt] = []
    """Ids of fields created by the change."""

    fields_moved: list[NonNegInt] = []
    """Ids of fields whose anchor pose changed."""

    timestamp_s: FiniteFloat
    """Service time of the change, seconds since the epoch."""
