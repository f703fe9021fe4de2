"""A mesh as PLY or GLB file bytes, through the encoder the composition root injects."""

from __future__ import annotations

from collections.abc import Callable

from ngm_service.core.errors import NotReady
from ngm_service.core.types import MeshResult

MeshEncoder = Callable[[MeshResult, str], bytes]
"""``(MeshResult, "ply" | "glb") -> bytes`` (``queries.mesh.mesh_to_bytes``)."""

EMPTY_PLY = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
    b"property float y\nproperty float z\nelement face 0\n"
    b"property list uchar int vertex_indices\nend_header\n"
)
"""The PLY of an empty map (trimesh cannot export zero vertices with colours)."""


def encode_mesh(encoder: MeshEncoder | None, mesh: MeshResult, fmt: str) -> bytes:
    """``encoder(mesh, fmt)``, or ``EMPTY_PLY`` for an empty mesh as PLY.

    Raises:
        NotReady: No encoder was configured.
    """
    if encoder is None:
        raise NotReady("this engine has no mesh encoder")
    if len(mesh.vertices_W) == 0 and fmt == "ply":
        return EMPTY_PLY
    return encoder(mesh, fmt)
