"""Settings of SDF queries, mesh extraction and view rendering."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class QueryConfig(BaseModel):
    """Blending and chunking of read-only map queries."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    knn: int = Field(2, ge=1, le=8)
    """k nearest fields blended per point."""
    distance_factor: float = Field(10.0, gt=0)
    """xi of the blending weights softmax(-xi d), per metre."""
    skip_weight: float = Field(1e-3, ge=0, lt=0.5)
    """Blending weights below this are dropped and the rest renormalised (saves evaluations)."""
    cpu_kernels: bool = True
    """On CPU, answer queries without autograd with the numba kernels (``map.cpu_kernels``)
    once compiled; false, or without numba, always uses the torch path."""
    chunk_points: int = Field(262_144, ge=1024)
    """Points evaluated per chunk (bounds memory for 10M-point queries)."""
    infer_batch_points: int = Field(131_072, ge=256)
    """Bound of (fields x points) per ``bank.infer`` call inside a chunk."""
    gradient_mode: Literal["auto", "autograd", "fd"] = "auto"
    """SDF gradient: autograd through the bank (auto falls back to finite differences when the
    bank is not differentiable in positions), or central finite differences."""
    gradient_eps_m: float = Field(0.005, gt=0)
    """Step of central finite differences for SDF gradients, metres."""
    mesh_voxel_size_m: float = Field(0.02, gt=0)
    """Default marching-cubes voxel size, metres."""
    mesh_min_iterations: int = Field(1, ge=0)
    """Fields trained fewer steps than this are left out of meshes."""
    mesh_cull_unseen: bool = True
    """Mesh only space some keyframe has seen (in front of its depth + tau); unobserved space
    behind walls is unconstrained and would hold spurious surfaces."""
    mesh_prior_first: bool = True
    """With the map's prior on (``map.prior``): find and march the surface on the prior alone
    (cheap), then move every vertex onto the zero set of prior + network by one Newton step
    along the prior's gradient. False marches prior + network everywhere (slower)."""
    mesh_skip_weight: float = Field(1e-3, ge=0, lt=0.5)
    """``skip_weight`` used while meshing (larger = fewer second-field evaluations)."""
    mesh_band_factor: float = Field(1.25, ge=1.0)
    """Coarse cells within this factor of their half diagonal of the surface are refined."""
    mesh_block_cells: int = Field(32, ge=4, le=128)
    """Marching-cubes block edge in voxels (a multiple of 8; blocks are cached)."""
    mesh_refine_steps: int = Field(8, ge=1)
    """With ``mesh_prior_first``: training steps a field takes before the mesh blocks within
    its reach are refined and coloured again (its triangles come from the prior and stay; the
    residual moves little per step on a map in use, and refining every block after every step
    made a live map's repeated mesh cost a full refinement). 1: after every step."""
    mesh_blocks_per_step: int = Field(64, ge=1)
    """Blocks computed per step of an incremental extraction (bounds memory and latency)."""
    mesh_coarse_factor: int = Field(4, ge=1, le=8)
    """Voxels per coarse cell of the surface search (lowered automatically when coarse cells
    would be too large for the truncation band); 1 evaluates candidate blocks densely."""
    render_far_m: float = Field(8.0, gt=0)
    """Far plane of rendered views, metres."""
    render_coarse_step_tau: float = Field(0.5, gt=0, le=1)
    """Step of the coarse surface search along rendered rays, in units of tau."""
    render_depth_samples: int = Field(16, ge=2)
    """Samples in [l_hit - tau, l_hit + tau] per ray (depth-guided density 2 tau / N)."""
    render_chunk_rays: int = Field(8192, ge=64)
    """Rays rendered per chunk."""
