"""Wire models <-> domain types: the only module that knows both.

Arrays from the wire are read-only views over the payload; they are copied here so that the
map may keep or write them (and torch does not warn about non-writable buffers).

Every pose is re-orthonormalised here (``_pose``): the schema accepts rotations within
``ngm_schemas.ROTATION_TOL`` of orthonormal, as real SLAM systems send them, and the domain
only ever sees exact rotations, so that its inverses by transposition stay exact and errors do
not grow as it composes poses.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ngm_schemas import (
    Ack,
    FrameMsg,
    GraphUpdateMsg,
    IntrinsicsMsg,
    KeyframeMsg,
    MapEvent,
    MeshReply,
    MeshRequest,
    NDArrayMsg,
    RenderReply,
    RenderRequest,
    SdfReply,
    SdfRequest,
    StatusReply,
    orthonormalize_pose,
    pose_to_numpy,
)
from ngm_service.core.types import (
    GraphUpdate,
    Intrinsics,
    Keyframe,
    MeshResult,
    RenderResult,
    SdfResult,
)
from ngm_service.engine import EngineEvent, EngineStatus

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]


def _pose(rows: list[list[float]]) -> np.ndarray:
    """A validated wire pose -> float64 4x4 with the nearest orthonormal rotation."""
    return orthonormalize_pose(pose_to_numpy(rows))


def intrinsics_from_wire(msg: IntrinsicsMsg) -> Intrinsics:
    """Wire intrinsics -> domain intrinsics."""
    return Intrinsics(msg.fx, msg.fy, msg.cx, msg.cy, msg.width, msg.height)


def keyframe_from_wire(msg: KeyframeMsg) -> Keyframe:
    """A validated ``KeyframeMsg`` -> ``Keyframe`` (images copied, depth in metres, pose
    re-orthonormalised)."""
    return Keyframe(
        keyframe_id=msg.keyframe_id,
        timestamp_s=msg.timestamp_s,
        rgb=np.array(msg.rgb.to_numpy(), dtype=np.uint8),
        depth_m=np.array(msg.depth_m(), dtype=np.float32),
        intrinsics=intrinsics_from_wire(msg.intrinsics),
        T_W_C=_pose(msg.T_W_C),
    )


def graph_from_wire(msg: GraphUpdateMsg) -> GraphUpdate:
    """A validated ``GraphUpdateMsg`` -> ``GraphUpdate`` (poses re-orthonormalised)."""
    return GraphUpdate(
        seq=msg.seq,
        poses_W_C={p.keyframe_id: _pose(p.T_W_C) for p in msg.poses},
        removed=tuple(msg.removed),
        edges=tuple((e.from_id, e.to_id, e.kind) for e in msg.edges),
    )


def frame_from_wire(msg: FrameMsg) -> tuple[np.ndarray, float]:
    """A validated ``FrameMsg`` -> (T_W_C re-orthonormalised, timestamp_s)."""
    return _pose(msg.T_W_C), msg.timestamp_s


def points_from_wire(msg: SdfRequest) -> np.ndarray:
    """The query points of an ``SdfRequest``, float32 ``[N, 3]`` (a writable copy)."""
    return np.array(msg.points.to_numpy(), dtype=np.float32)


def mesh_args_from_wire(msg: MeshRequest) -> tuple[float, Bounds | None]:
    """(voxel_size_m, bounds) of a ``MeshRequest`` (its ``since_version`` is read as is)."""
    if msg.bounds_min is None or msg.bounds_max is None:
        return msg.voxel_size_m, None
    lo, hi = msg.bounds_min, msg.bounds_max
    return msg.voxel_size_m, ((lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]))


def render_args_from_wire(msg: RenderRequest) -> tuple[np.ndarray, Intrinsics]:
    """(T_W_C re-orthonormalised, intrinsics) of a ``RenderRequest``."""
    return _pose(msg.T_W_C), intrinsics_from_wire(msg.intrinsics)


def sdf_to_wire(res: SdfResult, map_version: int) -> SdfReply:
    """``SdfResult`` -> ``SdfReply``."""
    return SdfReply(
        sdf_m=_arr(res.sdf_m, np.float32),
        observed=_arr(res.observed, np.bool_),
        grad=None if res.grad is None else _arr(res.grad, np.float32),
        color=None if res.color is None else _arr(res.color, np.uint8),
        map_version=map_version,
    )


def mesh_to_wire(res: MeshResult, fmt: str, data: bytes | None, map_version: int) -> MeshReply:
    """``MeshResult`` (+ encoded file bytes for ply/glb) -> ``MeshReply``."""
    arrays = fmt == "arrays"
    return MeshReply(
        format=fmt,  # type: ignore[arg-type]
        data=None if arrays else data,
        vertices=_arr(res.vertices_W, np.float32) if arrays else None,
        faces=_arr(res.faces, np.int32) if arrays else None,
        colors=_arr(res.colors, np.uint8) if arrays and res.colors is not None else None,
        num_vertices=len(res.vertices_W),
        num_faces=len(res.faces),
        map_version=map_version if res.map_version is None else res.map_version,
        extract_s=max(0.0, float(res.extract_s)),
        timings={k: max(0.0, float(v)) for k, v in res.timings.items()},
        **_region(res),
    )


def _region(res: MeshResult) -> dict[str, Any]:
    """The changed-region fields of a ``MeshReply`` (none for a whole mesh)."""
    if res.region_blocks is None:
        return {}
    return {
        "region_blocks": _arr(res.region_blocks, np.int32),
        "block_size_m": float(res.block_size_m or 0.0),
        "face_blocks": _arr(res.face_blocks, np.int32),
    }


def render_to_wire(res: RenderResult, outputs: list[str], map_version: int) -> RenderReply:
    """``RenderResult`` -> ``RenderReply`` with the requested outputs only."""
    return RenderReply(
        rgb=_arr(res.rgb, np.uint8) if "rgb" in outputs and res.rgb is not None else None,
        depth_m=(
            _arr(res.depth_m, np.float32)
            if "depth" in outputs and res.depth_m is not None
            else None
        ),
        normals=(
            _arr(res.normals_W, np.float32)
            if "normals" in outputs and res.normals_W is not None
            else None
        ),
        map_version=map_version,
    )


def ack(
    kind: str, map_version: int, *, id: int | None = None, duplicate: bool = False, detail: str = ""
) -> Ack:
    """An ``Ack`` message."""
    return Ack(
        kind=kind,
        id=id,
        duplicate=duplicate,
        map_version=map_version,  # type: ignore[arg-type]
        detail=detail,
    )


def status_to_wire(st: EngineStatus, **service: Any) -> StatusReply:
    """``EngineStatus`` + service facts (map_id, service_version, profile, ready,
    points_per_s, warnings) -> ``StatusReply``."""
    m = st.map
    memory = {"field_bank": float(m.field_bank_mb), "keyframe_store": float(m.keyframe_store_mb)}
    memory["keyframe_spill"] = float(m.keyframe_spill_mb)  # on disk (storage.keyframe_ram_mb)
    rss = _rss_mb()
    if rss is not None:
        memory["rss"] = rss
    return StatusReply(
        device=st.device,
        mode=st.mode,
        keyframes=m.keyframes,
        fields=m.fields,
        iterations=m.iterations,
        iterations_per_s=max(0.0, st.iterations_per_s),
        map_version=m.map_version,
        queue_depth={
            "query": st.queues.fast,
            "mesh_render": st.queues.slow,
            "ingest": st.queues.ingest,
        },
        memory=memory,
        uptime_s=max(0.0, st.uptime_s),
        last_graph_seq=m.last_graph_seq,
        field_steps_min=m.field_steps_min,
        field_steps_median=m.field_steps_median,
        warming=st.warm_up.warming,
        warming_kernels=list(st.warm_up.kernels),
        warming_s_left=st.warm_up.s_left,
        **{"warnings": list(st.warnings), **service},
    )


_EVENT_KINDS = {"keyframe", "graph", "reset"}


def event_to_wire(ev: EngineEvent) -> MapEvent | None:
    """``EngineEvent`` -> ``MapEvent`` (None for kinds that are not published)."""
    if ev.kind not in _EVENT_KINDS:
        return None
    return MapEvent(
        map_version=ev.map_version,
        kind=ev.kind,  # type: ignore[arg-type]
        fields_added=list(ev.fields_added),
        fields_moved=list(ev.fields_moved),
        timestamp_s=time.time(),
    )


def _arr(a: np.ndarray, dtype: Any) -> NDArrayMsg:
    return NDArrayMsg.from_numpy(np.ascontiguousarray(a, dtype=dtype))


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    import resource

    return pages * resource.getpagesize() / 2**20
