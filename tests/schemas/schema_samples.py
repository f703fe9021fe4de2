"""Deterministic sample messages for the schema tests, and the golden-file regenerator.

Regenerate the golden files (only when a wire change is intended, and review the diff):

    python tests/schemas/schema_samples.py
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ngm_schemas import (
    Ack,
    AdminRequest,
    ErrorCode,
    ErrorReply,
    FrameMsg,
    GraphEdgeMsg,
    GraphUpdateMsg,
    IntrinsicsMsg,
    KeyframeMsg,
    KeyframePose,
    MapEvent,
    MeshReply,
    MeshRequest,
    RenderReply,
    RenderRequest,
    SdfReply,
    SdfRequest,
    StatusReply,
    StatusRequest,
    WireMessage,
    encode,
)

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"


def pose(yaw: float = 0.3, t: tuple[float, float, float] = (1.0, -2.0, 0.5)) -> np.ndarray:
    """A rigid 4x4 pose: rotation about z by ``yaw`` radians, translation ``t``."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T


def intrinsics(width: int = 4, height: int = 3) -> IntrinsicsMsg:
    """Intrinsics of a ``width`` x ``height`` camera."""
    return IntrinsicsMsg(
        fx=525.0, fy=525.0, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height
    )


def keyframe(width: int = 4, height: int = 3, uint16: bool = False, **kw: Any) -> KeyframeMsg:
    """A keyframe with a gradient image and depth (float metres, or uint16 mm)."""
    rgb = (np.arange(height * width * 3) % 256).astype(np.uint8).reshape(height, width, 3)
    depth = np.linspace(0.0, 4.0, height * width, dtype=np.float32).reshape(height, width)
    fields: dict[str, Any] = {
        "keyframe_id": 7,
        "timestamp_s": 12.5,
        "T_W_C": pose(),
        "intrinsics": intrinsics(width, height),
        "rgb": rgb,
        "depth": (depth * 1000).astype(np.uint16) if uint16 else depth,
        "depth_scale": 1000.0 if uint16 else None,
    }
    fields.update(kw)
    return KeyframeMsg(**fields)


def samples() -> dict[str, WireMessage]:
    """One small, valid instance of every top-level message, by class name."""
    pts = np.array([[0.0, 0.0, 0.0], [0.5, -0.25, 2.0]], dtype=np.float32)
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=np.float32)
    msgs: list[WireMessage] = [
        keyframe(uint16=True),
        GraphUpdateMsg(
            seq=3,
            poses=[KeyframePose(keyframe_id=i, T_W_C=pose(0.1 * i)) for i in (1, 2)],
            removed=[5],
            edges=[GraphEdgeMsg(from_id=1, to_id=2), GraphEdgeMsg(from_id=2, to_id=1, kind="loop")],
        ),
        FrameMsg(frame_index=42, timestamp_s=13.25, T_W_C=pose(-0.2)),
        SdfRequest(points=pts, with_grad=True),
        SdfReply(
            sdf_m=np.array([-0.5, 1.0], dtype=np.float32),
            observed=np.array([True, False]),
            grad=np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=np.float32),
            color=np.array([[255, 0, 0], [0, 0, 0]], dtype=np.uint8),
            map_version=9,
        ),
        MeshRequest(
            voxel_size_m=0.05,
            bounds_min=[-1.0, -1.0, -1.0],
            bounds_max=[1.0, 1.0, 1.0],
            since_version=7,
        ),
        MeshReply(
            format="arrays",
            vertices=tri,
            faces=np.array([[0, 1, 2]], dtype=np.int32),
            colors=np.full((3, 3), 128, dtype=np.uint8),
            num_vertices=3,
            num_faces=1,
            map_version=9,
            extract_s=0.125,
            region_blocks=np.array([[0, 0, 0], [1, 0, 0]], dtype=np.int32),
            block_size_m=0.64,
            face_blocks=np.array([0], dtype=np.int32),
            timings={"evaluate_s": 0.1, "march_s": 0.02},
        ),
        RenderRequest(T_W_C=pose(), intrinsics=intrinsics(), outputs=["rgb", "depth", "normals"]),
        RenderReply(
            rgb=np.zeros((3, 4, 3), dtype=np.uint8),
            depth_m=np.ones((3, 4), dtype=np.float32),
            map_version=9,
        ),
        StatusRequest(),
        StatusReply(
            map_id="default",
            service_version="0.1.0",
            ready=True,
            device="cpu",
            profile="cpu",
            mode="mapping",
            keyframes=10,
            fields=4,
            iterations=1000,
            iterations_per_s=25.5,
            points_per_s=1.5e6,
            map_version=9,
            queue_depth={"keyframe": 0, "sdf": 1},
            memory={"rss": 512.25},
            uptime_s=60.0,
            last_graph_seq=3,
            warming=True,
            warming_kernels=["numba query kernels"],
            warming_s_left=12.5,
            warnings=["slow"],
        ),
        AdminRequest(),
        Ack(kind="keyframe", id=7, map_version=9),
        ErrorReply(code=ErrorCode.BUSY, message="queue full", details={"queue": "sdf"}),
        MapEvent(
            map_version=9, kind="graph", fields_added=[4], fields_moved=[1, 2], timestamp_s=1.5
        ),
    ]
    return {type(m).__name__: m for m in msgs}


def golden_path(name: str) -> Path:
    """Path of the golden hex file of message ``name``."""
    return GOLDEN_DIR / f"{name}.hex"


def to_hex(data: bytes) -> str:
    """Hex text, 64 characters per line, trailing newline (diff-friendly)."""
    text = data.hex()
    return "\n".join(text[i : i + 64] for i in range(0, len(text), 64)) + "\n"


def regen_golden() -> None:
    """Rewrite every golden file from ``samples()``."""
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name, msg in samples().items():
        golden_path(name).write_text(to_hex(encode(msg)), encoding="ascii")
        print(f"wrote {golden_path(name)}")


if __name__ == "__main__":
    regen_golden()
