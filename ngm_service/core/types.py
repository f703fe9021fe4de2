"""Domain value types shared across layers (numpy at the boundaries, no torch).

These are what the engine accepts and returns; the transport converts wire messages to and
from them, and nothing below the engine knows about the wire.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics; pixel (u, v) has its centre at (u, v) (OpenCV convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to another image size."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )


@dataclass(frozen=True)
class Keyframe:
    """A posed RGB-D keyframe as the map receives it.

    Attributes:
        keyframe_id: Id given by the SLAM front-end (unique per map).
        timestamp_s: Capture time, seconds.
        rgb: uint8 [H, W, 3].
        depth_m: float32 [H, W] z-depth in metres, 0 = missing.
        intrinsics: Camera of both images.
        T_W_C: float64 [4, 4] camera-to-world pose (OpenCV camera).
    """

    keyframe_id: int
    timestamp_s: float
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    T_W_C: np.ndarray


@dataclass(frozen=True)
class GraphUpdate:
    """New keyframe poses from the SLAM back-end (loop closure, bundle adjustment).

    Attributes:
        seq: Monotonic sequence number of the update (dedupe key).
        poses_W_C: keyframe id -> float64 [4, 4] corrected camera-to-world pose.
        removed: Keyframe ids the back-end deleted.
        edges: (from_id, to_id, kind) pose-graph edges, informational.
    """

    seq: int
    poses_W_C: dict[int, np.ndarray]
    removed: tuple[int, ...] = ()
    edges: tuple[tuple[int, int, str], ...] = ()


@dataclass(frozen=True)
class SdfResult:
    """Answer of an SDF query at N points.

    Attributes:
        sdf_m: float32 [N] signed distance in metres (+tau where unobserved).
        observed: bool [N] false outside every field.
        grad: float32 [N, 3] SDF gradient, or None when not asked.
        color: uint8 [N, 3] RGB, or None when not asked.
    """

    sdf_m: np.ndarray
    observed: np.ndarray
    grad: np.ndarray | None = None
    color: np.ndarray | None = None


@dataclass(frozen=True)
class MeshResult:
    """Triangle mesh in world coordinates.

    Attributes:
        vertices_W: float32 [V, 3].
        faces: int32 [F, 3].
        colors: uint8 [V, 3].
        extract_s: Wall time of the extraction, seconds.
        timings: Where a request's time went, seconds: the extraction's own stages
            (``evaluate_s``, ``march_s``, ``weld_s``, ``setup_s``) and, through the engine,
            ``queue_s`` (waiting for the worker), ``refusion_s`` (waiting for the keyframes and
            prior re-fusions before it: read your writes) and ``other_work_s`` (training and
            ingest between its units).
        map_version: The map version the mesh reflects (None: not known).
        region_blocks: int64 ``[B, 3]`` when the mesh holds only the blocks that changed
            since a version (a changed-region mesh): those blocks, of ``block_size_m`` each
            (block ``b`` spans ``[b, b + 1) * block_size_m``), whose triangles replace what a
            client had there (none: it is empty now); None for a whole mesh.
        face_blocks: int32 ``[F]`` row of ``region_blocks`` each face lies in (a region).
    """

    vertices_W: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    extract_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    map_version: int | None = None
    region_blocks: np.ndarray | None = None
    block_size_m: float | None = None
    face_blocks: np.ndarray | None = None


@dataclass(frozen=True)
class RenderResult:
    """A rendered view.

    Attributes:
        rgb: uint8 [H, W, 3] or None.
        depth_m: float32 [H, W] z-depth (0 where no surface) or None.
        normals_W: float32 [H, W, 3] unit world normals or None.
    """

    rgb: np.ndarray | None
    depth_m: np.ndarray | None
    normals_W: np.ndarray | None = None


@dataclass(frozen=True)
class StepReport:
    """What one training step did.

    Attributes:
        touched_field_ids: Fields whose parameters changed.
        losses: Loss name -> value (after weighting), plus ``total``.
        points: Number of sample points evaluated.
    """

    touched_field_ids: tuple[int, ...]
    losses: dict[str, float] = field(default_factory=dict)
    points: int = 0


@dataclass(frozen=True)
class MapStatus:
    """Counters of the map for status replies and logs."""

    keyframes: int
    fields: int
    iterations: int
    map_version: int
    last_graph_seq: int | None
    field_bank_mb: float
    keyframe_store_mb: float
    keyframes_in_ram: int = 0
    """Keyframes whose images own a row in RAM (all of them without a RAM cap)."""
    keyframes_spilled: int = 0
    """Keyframes whose images were spilled to disk (``storage.keyframe_ram_mb``)."""
    keyframe_spill_mb: float = 0.0
    """Size of the spill files on disk, MiB."""
    field_steps_min: int = 0
    """Fewest optimiser steps any live field has had (0 without fields): a field needs on the
    order of 100 before its surface is in place, so this says how converged the map is."""
    field_steps_median: float = 0.0
    """Median optimiser steps per live field (0 without fields)."""
