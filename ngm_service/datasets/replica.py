"""Replica sequences in the iMAP / NICE-SLAM layout, re-rendered from the GT mesh when needed.

Layout (``root`` holds ``cam_params.json`` and ``<scene>_mesh.ply``)::

    root/cam_params.json          {"camera": {w, h, fx, fy, cx, cy, scale}}
    root/<scene>_mesh.ply         GT mesh (world frame of traj.txt)
    root/<scene>/traj.txt         one row-major 4x4 camera-to-world pose per line (OpenCV)
    root/<scene>/results/frame%06d.jpg, depth%06d.png   (depth = png / scale)

Pixel convention: NICE-SLAM's renders put pixel centres half a pixel off the ``cx, cy`` written
in ``cam_params.json`` (measured on office0: ray-casting the GT mesh with ``cx - 0.5, cy - 0.5``
reproduces the shipped depth to a median of 0.18 mm, with ``cx, cy`` as written only to
1.4 mm). The reader therefore reports ``cx - 0.5, cy - 0.5`` (option ``pixel_offset``), which is
correct for the shipped images in our integer-pixel-centre convention, and uses the same
intrinsics for re-rendering, so real and re-rendered frames agree.

When the images are absent (``source=auto`` and any selected frame lacks its jpg or png), every
frame is ray cast from the GT mesh along ``traj.txt`` at ``width x height`` (default 640x360,
intrinsics scaled from the native ones) and cached on disk (see ``cache``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ngm_service.datasets.base import SequenceDataset, select_indices
from ngm_service.datasets.cache import RenderCache, cache_key
from ngm_service.datasets.types import Intrinsics

_DEFAULT_CAMERA = {
    "w": 1200,
    "h": 680,
    "fx": 600.0,
    "fy": 600.0,
    "cx": 599.5,
    "cy": 339.5,
    "scale": 6553.5,
}


def resolve_replica_paths(path: str | Path, scene: str | None = None) -> tuple[Path, Path]:
    """Find ``(root, scene_dir)`` from a scene folder or from the root that holds one.

    Args:
        path: Either the scene folder (with ``traj.txt``) or its parent.
        scene: Scene name when ``path`` is a root holding several scenes.

    Returns:
        ``(root, scene_dir)``.

    Raises:
        FileNotFoundError: No ``traj.txt`` can be found.
    """
    p = Path(path).expanduser()
    if scene is not None and (p / scene / "traj.txt").exists():
        return p, p / scene
    if (p / "traj.txt").exists():
        return p.parent, p
    scenes = sorted(d for d in p.glob("*/") if (d / "traj.txt").exists()) if p.is_dir() else []
    if len(scenes) == 1:
        return p, scenes[0]
    if not scenes:
        raise FileNotFoundError(f"no Replica scene (traj.txt) at {p}")
    names = ", ".join(d.name for d in scenes)
    raise FileNotFoundError(f"{p} holds several scenes ({names}); pass ?scene=NAME")


def read_traj_txt(path: str | Path) -> np.ndarray:
    """``[N, 4, 4]`` float64 poses from a file of row-major 4x4 matrices, one per line."""
    data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if data.shape[1] != 16:
        raise ValueError(f"{path}: expected 16 numbers per line, got {data.shape[1]}")
    return data.reshape(-1, 4, 4)


class ReplicaDataset(SequenceDataset):
    """A Replica / iMAP / NICE-SLAM sequence.

    Args:
        path: Scene folder or its root (see :func:`resolve_replica_paths`).
        width: Output width; None keeps the native width (files) or 640 (re-render).
        height: Output height; None keeps the native height (files) or 360 (re-render).
        stride: Keep every ``stride``-th frame.
        max_frames: Keep at most this many frames.
        source: ``"auto"`` (files when all present, else render), ``"files"`` or ``"render"``.
        cache: Cache re-rendered frames on disk.
        scene: Scene name when ``path`` is a root with several scenes.
        pixel_offset: Added to the file's ``cx, cy`` (see module doc).
        fps: Frame rate used for timestamps ``i / fps``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        width: int | None = None,
        height: int | None = None,
        stride: int = 1,
        max_frames: int | None = None,
        source: str = "auto",
        cache: bool = True,
        scene: str | None = None,
        pixel_offset: float = -0.5,
        fps: float = 30.0,
    ) -> None:
        self.root, self.scene_dir = resolve_replica_paths(path, scene)
        self.scene = self.scene_dir.name
        self.name = f"replica/{self.scene}"
        cam = dict(_DEFAULT_CAMERA)
        cam_file = self.root / "cam_params.json"
        if not cam_file.exists():
            cam_file = self.scene_dir / "cam_params.json"
        if cam_file.exists():
            cam.update(json.loads(cam_file.read_text())["camera"])
        self.depth_scale = float(cam["scale"])
        self.native_intrinsics = Intrinsics(
            fx=float(cam["fx"]),
            fy=float(cam["fy"]),
            cx=float(cam["cx"]) + pixel_offset,
            cy=float(cam["cy"]) + pixel_offset,
            width=int(cam["w"]),
            height=int(cam["h"]),
        )
        all_poses = read_traj_txt(self.scene_dir / "traj.txt")
        self._all_poses = all_poses
        self._src = select_indices(len(all_poses), stride, max_frames)
        self._poses_W_C = all_poses[self._src]
        self._timestamps_s = self._src.astype(np.float64) / fps
        mesh = self.root / f"{self.scene}_mesh.ply"
        self._gt_mesh_path = mesh if mesh.exists() else None

        have_files = all(
            self._rgb_path(i).exists() and self._depth_path(i).exists() for i in self._src
        )
        if source not in ("auto", "files", "render"):
            raise ValueError(f"source must be auto, files or render, got {source!r}")
        self.source = ("files" if have_files else "render") if source == "auto" else source
        if self.source == "render" and self._gt_mesh_path is None:
            raise FileNotFoundError(f"images missing and no GT mesh {mesh} to re-render from")
        if self.source == "render":
            width, height = width or 640, height or 360
        else:
            width = width or self.native_intrinsics.width
            height = height or self.native_intrinsics.height
        self._intrinsics = self.native_intrinsics.scaled(width, height)
        self._use_cache = cache
        self._caster = None
        self._cache: RenderCache | None = None

    def _rgb_path(self, i: int) -> Path:
        return self.scene_dir / "results" / f"frame{i:06d}.jpg"

    def _depth_path(self, i: int) -> Path:
        return self.scene_dir / "results" / f"depth{i:06d}.png"

    @property
    def source_indices(self) -> np.ndarray:
        """Index in ``traj.txt`` of every frame of this dataset."""
        return self._src.copy()

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        src = int(self._src[i])
        if self.source == "files":
            return self._load_files(src)
        return self._load_render(src)

    def _load_files(self, src: int) -> tuple[np.ndarray, np.ndarray]:
        from PIL import Image

        k = self._intrinsics
        with Image.open(self._rgb_path(src)) as im:
            im = im.convert("RGB")
            if im.size != (k.width, k.height):
                im = im.resize((k.width, k.height), Image.Resampling.BILINEAR)
            rgb = np.asarray(im, dtype=np.uint8).copy()
        with Image.open(self._depth_path(src)) as im:
            depth = np.asarray(im).astype(np.float32) / np.float32(self.depth_scale)
        if depth.shape != (k.height, k.width):
            d_im = Image.fromarray(depth)  # float32 -> mode "F"
            depth = np.asarray(d_im.resize((k.width, k.height), Image.Resampling.NEAREST))
        return rgb, np.ascontiguousarray(depth, dtype=np.float32)

    def _load_render(self, src: int) -> tuple[np.ndarray, np.ndarray]:
        if self._use_cache and self._cache is None:
            self._cache = RenderCache(self._render_key())
        if self._cache is not None:
            hit = self._cache.get(src)
            if hit is not None:
                return hit
        if self._caster is None:
            import trimesh

            from ngm_service.datasets.raycast import RayCaster

            mesh = trimesh.load(self._gt_mesh_path, process=False, force="mesh")
            self._caster = RayCaster(mesh)
        rgb, depth = self._caster.render(self._all_poses[src], self._intrinsics)
        if self._cache is not None:
            self._cache.put(src, rgb, depth)
        return rgb, depth

    def _render_key(self) -> str:
        from ngm_service.datasets.raycast import RENDERER_VERSION

        k = self._intrinsics
        return cache_key(
            Path(self._gt_mesh_path).read_bytes(),
            self._all_poses,
            np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], dtype=np.float64),
            RENDERER_VERSION,
        )
