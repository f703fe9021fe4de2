"""Map queries: signed distance at points, mesh extraction and rendering."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from ._base import FiniteFloat, NonNegFloat, NonNegInt, WireMessage, field_error
from .arrays import MAX_ARRAY_BYTES, ArraySpec, NDArrayMsg
from .camera import IntrinsicsMsg
from .pose import Pose4x4

__all__ = [
    "MAX_QUERY_POINTS",
    "MAX_RENDER_SIDE",
    "MeshReply",
    "MeshRequest",
    "RenderReply",
    "RenderRequest",
    "SdfReply",
    "SdfRequest",
]

MAX_QUERY_POINTS = 4_000_000
"""Most points in one ``SdfRequest``."""

MAX_RENDER_SIDE = 2048
"""Largest rendered width or height, pixels."""

_Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]


def _spec(dtype: str, *shape: int | str | None) -> ArraySpec:
    return ArraySpec(dtypes=(dtype,), shape=shape)


class SdfRequest(WireMessage):
    """Signed distance (and optionally gradient and colour) at world points."""

    points: Annotated[
        NDArrayMsg,
        ArraySpec(
            dtypes=("<f4",), shape=(None, 3), finite=True, min_len=1, max_len=MAX_QUERY_POINTS
        ),
    ]
    """Query points ``p_W``, float32 ``[N, 3]`` metres, 1 ≤ N ≤ ``MAX_QUERY_POINTS``."""

    with_grad: bool = False
    """Also return the SDF gradient."""

    with_color: bool = False
    """Also return the colour."""


class SdfReply(WireMessage):
    """Answer to ``SdfRequest``; row i answers point i."""

    sdf_m: Annotated[NDArrayMsg, _spec("<f4", "N")]
    """Signed distance, float32 ``[N]`` metres (positive outside)."""

    observed: Annotated[NDArrayMsg, _spec("|b1", "N")]
    """bool ``[N]``: the point lies in a field; where false it is unobserved and ``sdf_m`` is +1."""

    grad: Annotated[NDArrayMsg, _spec("<f4", "N", 3)] | None = None
    """SDF gradient, float32 ``[N, 3]``, when asked for."""

    color: Annotated[NDArrayMsg, _spec("|u1", "N", 3)] | None = None
    """Colour, uint8 RGB ``[N, 3]``, when asked for."""

    map_version: NonNegInt
    """Map version the answer was computed on."""

    @model_validator(mode="after")
    def _check_rows(self) -> SdfReply:
        n = self.sdf_m.shape[0]
        for name in ("observed", "grad", "color"):
            arr: NDArrayMsg | None = getattr(self, name)
            if arr is not None and arr.shape[0] != n:
                raise field_error(name, f"has {arr.shape[0]} rows but sdf_m has {n}")
        return self


class MeshRequest(WireMessage):
    """Extract a triangle mesh of the zero level set."""

    voxel_size_m: Annotated[float, Field(ge=0.005, le=0.5, allow_inf_nan=False)] = 0.02
    """Marching-cubes voxel size, metres."""

    bounds_min: _Vec3 | None = None
    """Lower corner of the world box to mesh, metres; set together with ``bounds_max``."""

    bounds_max: _Vec3 | None = None
    """Upper corner of the world box to mesh, metres; set together with ``bounds_min``."""

    format: Literal["ply", "glb", "arrays"] = "ply"
    """Reply as a PLY file, a GLB file, or raw arrays."""

    since_version: NonNegInt | None = None
    """Only what changed after this map version (a viewer's changed-region mesh: pass the
    ``map_version`` of the last reply): the reply's ``region_blocks`` lists the blocks whose
    triangles changed or went, and holds their triangles only. The service answers a whole
    mesh (no ``region_blocks``) when it cannot tell what changed since then."""

    @model_validator(mode="after")
    def _check_bounds(self) -> MeshRequest:
        lo, hi = self.bounds_min, self.bounds_max
        if (lo is None) != (hi is None):
            raise field_error("bounds_min" if lo is None else "bounds_max", "set both or neither")
        if (
            lo is not None
            and hi is not None
            and not all(a < b for a, b in zip(lo, hi, strict=True))
        ):
            raise field_error("bounds_max", f"must exceed bounds_min on every axis: {lo} vs {hi}")
        return self


class MeshReply(WireMessage):
    """Answer to ``MeshRequest``: file bytes (ply/glb) or arrays, never both."""

    format: Literal["ply", "glb", "arrays"]
    """Format of the reply, as requested."""

    data: bytes | None = Field(default=None, max_length=MAX_ARRAY_BYTES)
    """The PLY or GLB file; set iff ``format`` is ``"ply"`` or ``"glb"``."""

    vertices: Annotated[NDArrayMsg, _spec("<f4", "V", 3)] | None = None
    """Vertex positions, float32 ``[V, 3]`` metres; set iff ``format`` is ``"arrays"``."""

    faces: Annotated[NDArrayMsg, _spec("<i4", "F", 3)] | None = None
    """Triangles as vertex indices, int32 ``[F, 3]``; set iff ``format`` is ``"arrays"``."""

    colors: Annotated[NDArrayMsg, _spec("|u1", "V", 3)] | None = None
    """Vertex colours, uint8 RGB ``[V, 3]``; optional with ``"arrays"``."""

    num_vertices: NonNegInt
    """Vertex count."""

    num_faces: NonNegInt
    """Triangle count."""

    map_version: NonNegInt
    """Map version the mesh was extracted from."""

    extract_s: NonNegFloat
    """Extraction time, seconds."""

    region_blocks: Annotated[NDArrayMsg, _spec("<i4", "B", 3)] | None = None
    """With ``since_version``: the blocks (integer indices, block ``b`` spans
    ``[b, b + 1) * block_size_m`` in world metres) whose triangles changed since then; the
    triangles of the reply replace whatever a client had in them, and a block without any
    is empty now. None: a whole mesh."""

    block_size_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    """Edge of a block of ``region_blocks``, metres."""

    face_blocks: Annotated[NDArrayMsg, _spec("<i4", "F")] | None = None
    """Row of ``region_blocks`` each triangle belongs to (set with ``region_blocks``)."""

    timings: dict[Annotated[str, Field(max_length=32)], NonNegFloat] = Field(
        default={}, max_length=16
    )
    """Where the service spent the request's time, seconds: ``queue_s`` (waiting for the
    worker), ``refusion_s`` (waiting for keyframes and prior re-fusions sent before it),
    ``setup_s``, ``evaluate_s`` (fields), ``march_s`` (marching cubes), ``weld_s``,
    ``other_work_s`` (training and ingest between its units) and ``encode_s`` (PLY/GLB).
    The round trip less their sum is the transfer."""

    @model_validator(mode="after")
    def _check_payload(self) -> MeshReply:
        self._check_arrays()
        self._check_region()
        return self

    def _check_arrays(self) -> None:
        if self.format != "arrays":
            if self.data is None:
                raise field_error("data", f"required when format is {self.format!r}")
            for name in ("vertices", "faces", "colors"):
                if getattr(self, name) is not None:
                    raise field_error(name, f"must be null when format is {self.format!r}")
            return
        if self.data is not None:
            raise field_error("data", "must be null when format is 'arrays'")
        if self.vertices is None or self.faces is None:
            raise field_error("vertices" if self.vertices is None else "faces", "required")
        V, F = self.vertices.shape[0], self.faces.shape[0]
        if self.num_vertices != V:
            raise field_error("num_vertices", f"is {self.num_vertices} but vertices has {V} rows")
        if self.num_faces != F:
            raise field_error("num_faces", f"is {self.num_faces} but faces has {F} rows")
        if self.colors is not None and self.colors.shape[0] != V:
            raise field_error("colors", f"has {self.colors.shape[0]} rows but vertices has {V}")
        faces = self.faces.to_numpy()
        if faces.size and (int(faces.min()) < 0 or int(faces.max()) >= V):
            raise field_error("faces", f"indices must lie in [0, {V})")

    def _check_region(self) -> None:
        region = (self.region_blocks, self.block_size_m, self.face_blocks)
        if any(r is not None for r in region) and any(r is None for r in region):
            raise field_error("region_blocks", "set with block_size_m and face_blocks, or none")
        if self.face_blocks is not None and self.face_blocks.shape[0] != self.num_faces:
            raise field_error(
                "face_blocks", f"has {self.face_blocks.shape[0]} rows for {self.num_faces} faces"
            )


class RenderRequest(WireMessage):
    """Render the map from a camera."""

    T_W_C: Pose4x4
    """Camera-to-world pose to render from; rotation orthonormal within ``ROTATION_TOL`` (1e-2),
    re-orthonormalised by the service."""

    intrinsics: IntrinsicsMsg
    """Camera; ``width``/``height`` set the image size (≤ ``MAX_RENDER_SIDE``)."""

    outputs: list[Literal["rgb", "depth", "normals"]] = Field(
        default=["rgb", "depth"], min_length=1, max_length=3
    )
    """Images to render; unique."""

    @model_validator(mode="after")
    def _check(self) -> RenderRequest:
        K = self.intrinsics
        if K.width > MAX_RENDER_SIDE or K.height > MAX_RENDER_SIDE:
            raise field_error(
                "intrinsics",
                f"render size {K.width}x{K.height} exceeds {MAX_RENDER_SIDE}x{MAX_RENDER_SIDE}",
            )
        if len(set(self.outputs)) != len(self.outputs):
            raise field_error("outputs", f"duplicate entries in {self.outputs}")
        return self


class RenderReply(WireMessage):
    """Answer to ``RenderRequest``; each requested image, all of the same size."""

    rgb: Annotated[NDArrayMsg, _spec("|u1", "H", "W", 3)] | None = None
    """Colour, uint8 RGB ``[H, W, 3]``."""

    depth_m: Annotated[NDArrayMsg, _spec("<f4", "H", "W")] | None = None
    """Z-depth, float32 ``[H, W]`` metres; 0 where nothing was hit."""

    normals: Annotated[NDArrayMsg, _spec("<f4", "H", "W", 3)] | None = None
    """Unit surface normals in the world frame, float32 ``[H, W, 3]``."""

    map_version: NonNegInt
    """Map version the images were rendered from."""

    @model_validator(mode="after")
    def _check_sizes(self) -> RenderReply:
        size: tuple[int, int] | None = None
        for name in ("rgb", "depth_m", "normals"):
            arr: NDArrayMsg | None = getattr(self, name)
            if arr is None:
                continue
            hw = (arr.shape[0], arr.shape[1])
            if size is not None and hw != size:
                raise field_error(name, f"size {hw} differs from {size}")
            size = hw
        return self
