"""Plain result types of ``NgmClient`` calls (numpy arrays, no wire models) and the helpers
that build its requests (intrinsics, wire messages with the field named on a bad argument)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ngm_client.errors import NgmInvalidRequest
from ngm_schemas import IntrinsicsMsg, MeshReply, RenderReply, SdfReply, schema_error_from

M = TypeVar("M")


@dataclass(frozen=True)
class SdfQueryResult:
    """Answer of ``NgmClient.sdf``; row i answers point i.

    Attributes:
        sdf_m: float32 ``[N]`` signed distance, metres (positive outside).
        observed: bool ``[N]``; False where no field covers the point (treat as unknown).
        grad: float32 ``[N, 3]`` or None.
        color: uint8 ``[N, 3]`` or None.
        map_version: Map version the answer was computed on.
    """

    sdf_m: np.ndarray
    observed: np.ndarray
    grad: np.ndarray | None
    color: np.ndarray | None
    map_version: int

    @staticmethod
    def from_reply(r: SdfReply) -> SdfQueryResult:
        """Build from the wire reply."""
        return SdfQueryResult(
            sdf_m=r.sdf_m.to_numpy(),
            observed=r.observed.to_numpy(),
            grad=None if r.grad is None else r.grad.to_numpy(),
            color=None if r.color is None else r.color.to_numpy(),
            map_version=r.map_version,
        )


@dataclass(frozen=True)
class Mesh:
    """Answer of ``NgmClient.mesh``.

    Attributes:
        format: ``ply``, ``glb`` or ``arrays``.
        data: The PLY/GLB file (None for ``arrays``).
        vertices: float32 ``[V, 3]`` (``arrays`` only).
        faces: int32 ``[F, 3]`` (``arrays`` only).
        colors: uint8 ``[V, 3]`` or None.
        num_vertices: Vertex count.
        num_faces: Triangle count.
        map_version: Map version the mesh was extracted from.
        extract_s: Extraction time in the service, seconds.
        timings: Where the service spent the request's time (``MeshReply.timings``).
        region_blocks: int32 ``[B, 3]`` blocks a changed-region mesh holds (their triangles
            replace a client's there; a block without any is empty now); None: a whole mesh.
        block_size_m: Edge of those blocks, metres (block ``b`` spans ``[b, b + 1) * edge``).
        face_blocks: int32 ``[F]`` row of ``region_blocks`` of each triangle.
    """

    format: str
    data: bytes | None
    vertices: np.ndarray | None
    faces: np.ndarray | None
    colors: np.ndarray | None
    num_vertices: int
    num_faces: int
    map_version: int
    extract_s: float
    timings: dict[str, float] = field(default_factory=dict)
    region_blocks: np.ndarray | None = None
    block_size_m: float | None = None
    face_blocks: np.ndarray | None = None

    @staticmethod
    def from_reply(r: MeshReply) -> Mesh:
        """Build from the wire reply."""
        return Mesh(
            format=r.format,
            data=r.data,
            vertices=None if r.vertices is None else r.vertices.to_numpy(),
            faces=None if r.faces is None else r.faces.to_numpy(),
            colors=None if r.colors is None else r.colors.to_numpy(),
            num_vertices=r.num_vertices,
            num_faces=r.num_faces,
            map_version=r.map_version,
            extract_s=r.extract_s,
            timings=dict(r.timings),
            region_blocks=None if r.region_blocks is None else r.region_blocks.to_numpy(),
            block_size_m=r.block_size_m,
            face_blocks=None if r.face_blocks is None else r.face_blocks.to_numpy(),
        )

    def save(self, path: str | Path) -> Path:
        """Write the PLY/GLB file.

        Raises:
            ValueError: The mesh was requested as ``arrays``.
        """
        if self.data is None:
            raise ValueError("mesh was requested as arrays; there is no file to save")
        out = Path(path)
        out.write_bytes(self.data)
        return out


@dataclass(frozen=True)
class RenderedView:
    """Answer of ``NgmClient.render``.

    Attributes:
        rgb: uint8 ``[H, W, 3]`` or None.
        depth_m: float32 ``[H, W]`` z-depth, 0 where nothing was hit, or None.
        normals: float32 ``[H, W, 3]`` world normals, or None.
        map_version: Map version rendered.
    """

    rgb: np.ndarray | None
    depth_m: np.ndarray | None
    normals: np.ndarray | None
    map_version: int

    @staticmethod
    def from_reply(r: RenderReply) -> RenderedView:
        """Build from the wire reply."""
        return RenderedView(
            rgb=None if r.rgb is None else r.rgb.to_numpy(),
            depth_m=None if r.depth_m is None else r.depth_m.to_numpy(),
            normals=None if r.normals is None else r.normals.to_numpy(),
            map_version=r.map_version,
        )


_FIELDS = ("fx", "fy", "cx", "cy", "width", "height")


def as_intrinsics(obj: Any, width: int | None = None, height: int | None = None) -> IntrinsicsMsg:
    """Intrinsics from an ``IntrinsicsMsg``, a dict or an object with fx, fy, cx, cy, width,
    height; rescaled (pixel centres at integers) when ``width``/``height`` differ.

    Raises:
        NgmInvalidRequest: A size below 1, a missing value, or intrinsics the wire schema
            refuses (the field named), before anything is sent.

    Example:
        >>> as_intrinsics({"fx": 500, "fy": 500, "cx": 319.5, "cy": 239.5,
        ...                "width": 640, "height": 480}, 320, 240).cx
        159.5
    """
    if isinstance(obj, IntrinsicsMsg):
        vals = obj.model_dump()
    elif isinstance(obj, dict):
        missing = [k for k in _FIELDS if k not in obj]
        if missing:
            raise NgmInvalidRequest(f"invalid request: intrinsics: missing {', '.join(missing)}")
        vals = {k: obj[k] for k in _FIELDS}
    else:
        vals = {k: getattr(obj, k) for k in _FIELDS}
    w = int(vals["width"] if width is None else width)
    h = int(vals["height"] if height is None else height)
    for name, value in (("width", w), ("height", h)):
        if value < 1:  # 0 must not mean "the camera's own size"
            raise NgmInvalidRequest(f"invalid request: {name}: must be >= 1, got {value}")
    try:
        given = IntrinsicsMsg(**{k: vals[k] for k in _FIELDS})
        sx, sy = w / given.width, h / given.height
        return IntrinsicsMsg(
            fx=given.fx * sx,
            fy=given.fy * sy,
            cx=(given.cx + 0.5) * sx - 0.5,
            cy=(given.cy + 0.5) * sy - 0.5,
            width=w,
            height=h,
        )
    except ValueError as exc:  # pydantic's ValidationError: the client promises NgmInvalidRequest
        raise NgmInvalidRequest(
            f"invalid request: intrinsics: {schema_error_from(exc).message}"
        ) from None


def build_message(model: Callable[..., M], **fields: Any) -> M:
    """Build a wire message; invalid arguments raise ``NgmInvalidRequest`` naming the field."""
    try:
        return model(**fields)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        message = schema_error_from(exc).message if hasattr(exc, "errors") else str(exc)
        raise NgmInvalidRequest(f"invalid request: {message}") from None
