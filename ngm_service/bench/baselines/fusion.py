"""TSDF fusion with Open3D's ``ScalableTSDFVolume``, then marching cubes (the fusion core).

Open3D (``open3d-cpu==0.19.0``; 0.20.0's ScalableTSDFVolume extracts empty meshes) is imported
lazily, inside the functions that need it. The fusion sees exactly the frames and poses it is
given: :class:`~ngm_service.datasets.types.Frame` objects or ``(rgb, depth_m, intrinsics,
T_W_C)`` tuples. Use it through :mod:`ngm_service.bench.baselines.tsdf`.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ngm_service.datasets.types import Frame, Intrinsics

if TYPE_CHECKING:
    import trimesh

FrameLike = Frame | tuple[np.ndarray, np.ndarray, Intrinsics, np.ndarray]


def open3d_module() -> Any:
    """Import Open3D, first defaulting OpenMP to passive waiting (``OMP_WAIT_POLICY``).

    libgomp spin-waits by default; on a busy shared machine that made integration up to 10x
    slower (measured on 2 cores at load 8). The variable is read when libgomp loads, so it only
    applies if nothing loaded libgomp before; an explicit user setting is kept.
    """
    if "open3d" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import open3d

    return open3d


@dataclass(frozen=True)
class TsdfConfig:
    """TSDF fusion parameters.

    Attributes:
        voxel_m: Voxel edge length in metres (1, 2 or 4 cm in the benchmarks).
        sdf_trunc_m: Truncation distance in metres; None means 4 x ``voxel_m``.
        depth_trunc_m: Depth beyond this many metres is ignored.
        colour: Integrate RGB (True) or geometry only.
    """

    voxel_m: float = 0.02
    sdf_trunc_m: float | None = None
    depth_trunc_m: float = 5.0
    colour: bool = True

    @property
    def trunc_m(self) -> float:
        """The effective truncation distance in metres."""
        return 4.0 * self.voxel_m if self.sdf_trunc_m is None else float(self.sdf_trunc_m)


@dataclass
class TsdfResult:
    """A fused mesh and what it cost.

    Attributes:
        mesh: The extracted mesh (vertex colours when integrated), world frame.
        n_frames: Frames integrated.
        integrate_s: Total integration time in seconds (image conversion included).
        extract_s: Marching-cubes extraction time in seconds.
        config: The fusion parameters.
        frame_s: Integration time of each frame in seconds.
    """

    mesh: trimesh.Trimesh
    n_frames: int
    integrate_s: float
    extract_s: float
    config: TsdfConfig = field(default_factory=TsdfConfig)
    frame_s: list[float] = field(default_factory=list)

    @property
    def integrate_ms_per_frame(self) -> float:
        """Mean integration time per frame in milliseconds."""
        return 1e3 * self.integrate_s / max(self.n_frames, 1)

    @property
    def total_s(self) -> float:
        """Integration plus extraction, seconds: the time to a mesh from the raw frames."""
        return self.integrate_s + self.extract_s

    def timings(self) -> dict[str, Any]:
        """JSON-ready summary: voxel, truncation, counts and timings."""
        return {
            "voxel_m": self.config.voxel_m,
            "sdf_trunc_m": self.config.trunc_m,
            "depth_trunc_m": self.config.depth_trunc_m,
            "n_frames": self.n_frames,
            "integrate_ms_per_frame": round(self.integrate_ms_per_frame, 3),
            "integrate_ms_median": round(1e3 * float(np.median(self.frame_s)), 3)
            if self.frame_s
            else None,
            "integrate_s": round(self.integrate_s, 4),
            "extract_s": round(self.extract_s, 4),
            "total_s": round(self.total_s, 4),
            "n_vertices": len(self.mesh.vertices),
            "n_triangles": len(self.mesh.faces),
        }


def as_tuple(frame: FrameLike) -> tuple[np.ndarray, np.ndarray, Intrinsics, np.ndarray]:
    """``(rgb, depth_m, intrinsics, T_W_C)`` of a Frame or of such a tuple."""
    if isinstance(frame, Frame):
        return frame.rgb, frame.depth_m, frame.intrinsics, frame.T_W_C
    rgb, depth_m, intrinsics, T_W_C = frame
    return rgb, depth_m, intrinsics, T_W_C


class TsdfFusion:
    """Incremental TSDF fusion into one Open3D ``ScalableTSDFVolume``."""

    def __init__(self, config: TsdfConfig | None = None) -> None:
        """Create an empty volume.

        Args:
            config: Fusion parameters (defaults: 2 cm voxels, 8 cm truncation).
        """
        o3d = open3d_module()
        self.config = config or TsdfConfig()
        colour_type = (
            o3d.pipelines.integration.TSDFVolumeColorType.RGB8
            if self.config.colour
            else o3d.pipelines.integration.TSDFVolumeColorType.NoColor
        )
        self._volume = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=float(self.config.voxel_m),
            sdf_trunc=float(self.config.trunc_m),
            color_type=colour_type,
        )
        self._o3d_intrinsics: dict[Intrinsics, Any] = {}
        self.n_frames = 0
        self.integrate_s = 0.0
        self.frame_s: list[float] = []

    def integrate(
        self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics, T_W_C: np.ndarray
    ) -> float:
        """Fuse one frame.

        Args:
            rgb: uint8 ``[H, W, 3]``.
            depth_m: float32 ``[H, W]`` z-depth in metres, 0 where missing.
            intrinsics: Pinhole intrinsics of the frame.
            T_W_C: 4x4 camera-to-world pose, OpenCV convention.

        Returns:
            The seconds this frame took (image conversion included).
        """
        o3d = open3d_module()
        t0 = time.perf_counter()
        cam = self._o3d_intrinsics.get(intrinsics)
        if cam is None:
            cam = o3d.camera.PinholeCameraIntrinsic(
                int(intrinsics.width),
                int(intrinsics.height),
                float(intrinsics.fx),
                float(intrinsics.fy),
                float(intrinsics.cx),
                float(intrinsics.cy),
            )
            self._o3d_intrinsics[intrinsics] = cam
        depth = np.ascontiguousarray(depth_m, dtype=np.float32)
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32, copy=False)
        colour = np.ascontiguousarray(rgb, dtype=np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(colour),
            o3d.geometry.Image(depth),
            depth_scale=1.0,
            depth_trunc=float(self.config.depth_trunc_m),
            convert_rgb_to_intensity=False,
        )
        T_C_W = np.linalg.inv(np.asarray(T_W_C, dtype=np.float64))
        self._volume.integrate(rgbd, cam, T_C_W)
        dt = time.perf_counter() - t0
        self.n_frames += 1
        self.integrate_s += dt
        self.frame_s.append(dt)
        return dt

    def integrate_all(self, frames: Iterable[FrameLike]) -> None:
        """Fuse every frame of ``frames`` in order (Frames or ``(rgb, depth, K, T_W_C)``)."""
        for frame in frames:
            self.integrate(*as_tuple(frame))

    def extract(self) -> TsdfResult:
        """Run marching cubes over the volume.

        Returns:
            The mesh (trimesh, uint8 vertex colours when integrated) and this volume's timings.
        """
        import trimesh

        t0 = time.perf_counter()
        o3d_mesh = self._volume.extract_triangle_mesh()
        vertices = np.asarray(o3d_mesh.vertices, dtype=np.float64)
        faces = np.asarray(o3d_mesh.triangles, dtype=np.int64)
        colours = None
        if self.config.colour and o3d_mesh.has_vertex_colors():
            rgb = np.clip(np.asarray(o3d_mesh.vertex_colors) * 255.0 + 0.5, 0, 255)
            colours = np.concatenate(
                [rgb.astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], axis=1
            )
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colours, process=False)
        extract_s = time.perf_counter() - t0
        return TsdfResult(
            mesh, self.n_frames, self.integrate_s, extract_s, self.config, list(self.frame_s)
        )


def fuse(frames: Iterable[FrameLike], config: TsdfConfig | None = None) -> TsdfResult:
    """Fuse ``frames`` (with the poses they carry) and extract the mesh.

    Args:
        frames: Frames or ``(rgb, depth_m, intrinsics, T_W_C)`` tuples.
        config: Fusion parameters.

    Returns:
        The mesh with its integration and extraction timings.
    """
    fusion = TsdfFusion(config)
    fusion.integrate_all(frames)
    return fusion.extract()
