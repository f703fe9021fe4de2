"""Settings of SDF queries, mesh extraction and view rendering."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class QueryConfig(BaseModel):
    """Blending and chunking of read-only map queries."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    knn: int = Field(2, ge=1, le=8)
    """k nearest fields blended per point."""
    distance_factor: float = Field(10.0, gt=0)
    """xi of the blending weights softmax(-xi d), per metre."""
    chunk_points: int = Field(262_144, ge=1024)
    """Points evaluated per chunk (bounds memory for 10M-point queries)."""
    gradient_eps_m: float = Field(0.005, gt=0)
    """Step of central finite differences for SDF gradients, metres."""
    mesh_voxel_size_m: float = Field(0.02, gt=0)
    """Default marching-cubes voxel size, metres."""
    mesh_min_iterations: int = Field(1, ge=0)
    """Fields trained fewer steps than this are left out of meshes."""
    render_far_m: float = Field(8.0, gt=0)
    """Far plane of rendered views, metres."""
