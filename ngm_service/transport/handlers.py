"""Request handlers: payload bytes in, reply bytes out (exceptions become ``reply_err``).

Each handler decodes and validates the payload, converts it to a domain command, waits for the
engine's future within the request's deadline, and encodes the reply. They run on the receive
threads of ``server.NgmServer``, never on a Zenoh callback thread or the engine worker.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any

from ngm_schemas import (
    AdminRequest,
    GraphUpdateMsg,
    KeyframeMsg,
    MeshRequest,
    RenderRequest,
    SdfRequest,
    StatusRequest,
    decode,
    encode,
)
from ngm_service.core.errors import InvalidInput
from ngm_service.engine import (
    ApplyGraphUpdate,
    ExtractMesh,
    GetStatus,
    IngestKeyframe,
    MappingEngine,
    QuerySdf,
    RenderView,
    ResetMap,
    SaveMap,
)
from ngm_service.transport import convert


@dataclass(frozen=True)
class ServiceInfo:
    """Facts about the service instance that status replies carry."""

    map_id: str
    profile: str
    service_version: str
    max_query_points: int
    query_timeout_s: float
    ingest_timeout_s: float
    slow_timeout_s: float


@dataclass
class _Throughput:
    """SDF points answered over the last few seconds."""

    window_s: float = 5.0
    samples: deque[tuple[float, int]] = field(default_factory=deque)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, n: int) -> None:
        with self.lock:
            self.samples.append((time.monotonic(), n))

    def rate(self) -> float:
        now = time.monotonic()
        with self.lock:
            while self.samples and now - self.samples[0][0] > self.window_s:
                self.samples.popleft()
            total = sum(n for _, n in self.samples)
        return total / self.window_s


class Handlers:
    """One method per key of DESIGN.md §3; each maps request bytes to reply bytes.

    Args:
        engine: The running engine.
        info: Facts for status replies and request limits.
    """

    def __init__(self, engine: MappingEngine, info: ServiceInfo) -> None:
        self.engine = engine
        self.info = info
        self._points = _Throughput()

    def _deadline(self, timeout_s: float) -> float:
        return time.monotonic() + timeout_s

    def keyframe(self, payload: bytes) -> bytes:
        """``KeyframeMsg`` -> ``Ack`` once the keyframe is stored (duplicates: ``duplicate``)."""
        msg = decode(payload, KeyframeMsg)
        cmd = IngestKeyframe(convert.keyframe_from_wire(msg), writer=msg.writer_id)
        result = self.engine.call(cmd, self.info.ingest_timeout_s)
        ack = convert.ack(
            "keyframe",
            self.engine.map_version,
            id=msg.keyframe_id,
            duplicate=bool(result.duplicate),
        )
        return encode(ack)

    def graph(self, payload: bytes) -> bytes:
        """``GraphUpdateMsg`` -> ``Ack`` once applied (a repeated ``seq``: ``duplicate``)."""
        msg = decode(payload, GraphUpdateMsg)
        cmd = ApplyGraphUpdate(convert.graph_from_wire(msg), writer=msg.writer_id)
        result = self.engine.call(cmd, self.info.ingest_timeout_s)
        ack = convert.ack(
            "graph", self.engine.map_version, id=msg.seq, duplicate=bool(result.duplicate)
        )
        return encode(ack)

    def sdf(self, payload: bytes) -> bytes:
        """``SdfRequest`` -> ``SdfReply``."""
        msg = decode(payload, SdfRequest)
        n = msg.points.shape[0]
        if n > self.info.max_query_points:
            raise InvalidInput(
                f"points: {n} points exceed this service's limit of {self.info.max_query_points}"
            )
        timeout_s = self.info.query_timeout_s
        cmd = QuerySdf(
            convert.points_from_wire(msg),
            with_grad=msg.with_grad,
            with_color=msg.with_color,
            deadline_s=self._deadline(timeout_s),
        )
        result = self.engine.call(cmd, timeout_s)
        self._points.add(n)
        return encode(convert.sdf_to_wire(result, self.engine.map_version))

    def mesh(self, payload: bytes) -> bytes:
        """``MeshRequest`` -> ``MeshReply`` (PLY/GLB encoded on this thread)."""
        msg = decode(payload, MeshRequest)
        voxel_size_m, bounds = convert.mesh_args_from_wire(msg)
        timeout_s = self.info.slow_timeout_s
        cmd = ExtractMesh(
            voxel_size_m, bounds, msg.since_version, deadline_s=self._deadline(timeout_s)
        )
        result = self.engine.call(cmd, timeout_s)
        t0 = time.perf_counter()
        data = None if msg.format == "arrays" else self.engine.encode_mesh(result, msg.format)
        result.timings["encode_s"] = time.perf_counter() - t0
        return encode(convert.mesh_to_wire(result, msg.format, data, self.engine.map_version))

    def render(self, payload: bytes) -> bytes:
        """``RenderRequest`` -> ``RenderReply``."""
        msg = decode(payload, RenderRequest)
        T_W_C, intrinsics = convert.render_args_from_wire(msg)
        timeout_s = self.info.slow_timeout_s
        cmd = RenderView(T_W_C, intrinsics, deadline_s=self._deadline(timeout_s))
        result = self.engine.call(cmd, timeout_s)
        return encode(convert.render_to_wire(result, list(msg.outputs), self.engine.map_version))

    def status(self, payload: bytes) -> bytes:
        """``StatusRequest`` (or an empty payload) -> ``StatusReply``."""
        decode(payload, StatusRequest, allow_empty=True)
        timeout_s = self.info.query_timeout_s
        st = self.engine.call(GetStatus(deadline_s=self._deadline(timeout_s)), timeout_s)
        return encode(convert.status_to_wire(st, **self._service_facts()))

    def save(self, payload: bytes) -> bytes:
        """``AdminRequest`` -> ``Ack`` with the checkpoint's file name in ``detail`` (e.g.
        ``ckpt-000003.ngmc``; not its path: a client has no business knowing the host's
        folders)."""
        decode(payload, AdminRequest, allow_empty=True)
        path = self.engine.call(SaveMap(), self.info.ingest_timeout_s)
        name = PurePath(str(path)).name
        return encode(convert.ack("save", self.engine.map_version, detail=name))

    def reset(self, payload: bytes) -> bytes:
        """``AdminRequest`` -> ``Ack`` once the map is empty."""
        decode(payload, AdminRequest, allow_empty=True)
        self.engine.call(ResetMap(), self.info.ingest_timeout_s)
        return encode(convert.ack("reset", self.engine.map_version))

    def _service_facts(self) -> dict[str, Any]:
        return {
            "map_id": self.info.map_id,
            "profile": self.info.profile,
            "service_version": self.info.service_version,
            "ready": self.engine.running,
            "points_per_s": self._points.rate(),
        }
