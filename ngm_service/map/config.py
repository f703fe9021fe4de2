"""Settings of the field bank, the encodings and the anchoring rules (defaults = the paper)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class EncodingConfig(BaseModel):
    """Multi-resolution hash encoding shared by every field."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    kind: Literal["permutohedral", "hashgrid"] = "permutohedral"
    """Encoding type: the paper's permutohedral lattice or a voxel hash grid."""
    levels: int = Field(16, ge=1, le=32)
    """Number of resolution levels."""
    features_per_level: int = Field(2, ge=1, le=8)
    """Features per level (the paper's code uses 2)."""
    log2_table_size: int = Field(12, ge=6, le=22)
    """log2 of the hash-table entries per level (T = 2^12 in the paper)."""
    coarsest_scale: float = Field(1.0, gt=0)
    """Lattice scale of the coarsest level, in units of the field cube (2 r)."""
    finest_scale: float = Field(1e-4, gt=0)
    """Lattice scale of the finest level, in units of the field cube (2 r)."""
    init_scale: float = Field(1e-5, ge=0)
    """Standard deviation of the initial table values."""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile of the index maths: auto tries it and falls back to eager on failure."""
    compile_background: bool = True
    """Compile new shapes in a background thread (calls run eager meanwhile, never stall)."""
    hash_min_resolution: int = Field(16, ge=1)
    """Voxel hash grid only: cells per field-cube edge at the coarsest level."""
    hash_max_resolution: int = Field(2048, ge=1)
    """Voxel hash grid only: cells per field-cube edge at the finest level."""
    channel_threads: bool = True
    """CPU only: gather/scatter each feature channel in its own Python thread."""


class PriorConfig(BaseModel):
    """Explicit SDF prior per field: a dense TSDF grid fused from depth in the field's frame.

    With the prior on, a field's output is ``prior + network``: the grid answers geometry and
    colour from the first keyframe that sees the field, and the network (zero at start) learns
    the residual. The grid lives in the field's own frame, so it moves with the anchor like
    the network does. Off in the ``paper`` profile (the paper's method)."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    enabled: bool = False
    """Fuse depth into a per-field TSDF grid and add it to the network's output."""
    voxel_size_m: float = Field(0.032, gt=0.005, le=0.5)
    """Largest spacing of the grid points, metres; the grid spans the field's cube
    [-r, r]^3 with ceil(2 r / voxel) + 1 points per axis."""
    max_weight: int = Field(64, ge=1, le=255)
    """Cap of the per-voxel observation count (the running average then forgets slowly)."""
    color: bool = True
    """Also fuse colour (near the surface) and add it to the network's colour."""
    refuse_tolerance_m: float = Field(0.01, gt=0)
    """A field whose contributing keyframes moved relative to its parent by more than this
    (at the field's rim) after a graph update is fused again from them at their new poses."""


class MapConfig(BaseModel):
    """The neural graph map: field geometry, MLP and anchoring."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    field_radius_m: float = Field(1.0, gt=0)
    """Radius r of every field's sphere, metres."""
    truncation_m: float = Field(0.1, gt=0)
    """Truncation distance tau, metres (0.1 synthetic, 0.2 real); the network's s is SDF / tau."""
    geometry_factor: float = Field(20.0, gt=0)
    """eta of the occupancy o = 4 sigmoid(eta s) sigmoid(-eta s)."""
    hidden_dim: int = Field(32, ge=4, le=256)
    """Width of the hidden layer of each field's MLP."""
    encoding: EncodingConfig = EncodingConfig()
    """Hash encoding of each field."""
    prior: PriorConfig = PriorConfig()
    """Explicit TSDF prior per field (off = the paper's network-only fields)."""
    parent_rule: Literal["closest", "creator"] = "closest"
    """Anchor of a field: the closest observing keyframe (paper) or the creating one (code)."""
    initial_capacity: int = Field(32, ge=1)
    """Preallocated field slots; grows by a quarter (at least 8 slots) when full: a slot with
    the prior is ~2.9 MB, and a map pays for the slots it holds, used or not."""
    min_depth_m: float = Field(0.05, ge=0)
    """Depth below this is treated as missing."""
    max_depth_m: float = Field(10.0, gt=0)
    """Depth above this is treated as missing."""
    instantiation_stride: int = Field(1, ge=1, le=16)
    """New fields are planned from every ``n``-th depth pixel along both axes (1: all, as the
    paper). A field covers a 2 m sphere, so a 640x360 image at stride 4 (14k points) finds the
    same cells as its 230k points, at a sixteenth of the back-projection and kd-tree cost."""
