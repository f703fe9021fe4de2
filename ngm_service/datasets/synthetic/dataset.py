"""``synthetic:room`` and ``synthetic:apartment`` datasets: frames ray cast on demand."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from ngm_service.datasets.base import SequenceDataset
from ngm_service.datasets.synthetic.noise import kinect_noise
from ngm_service.datasets.synthetic.scenes import SyntheticScene, make_scene
from ngm_service.datasets.types import Intrinsics


class SyntheticDataset(SequenceDataset):
    """A procedural scene seen along its closed camera path, with exact ground truth.

    Frames are rendered when indexed and not kept (rendering is deterministic). The ground-truth
    mesh is written once, on first access of :attr:`gt_mesh_path`, into the user cache dir; use
    :attr:`scene` for the in-memory mesh.

    Args:
        kind: ``"room"`` (outward-looking scan of one room) or ``"apartment"`` (a loop through
            four rooms that returns to its start).
        seed: Scene and path seed.
        frames: Number of frames along one loop.
        rooms: Apartment only: 4 (default), 3 or 2 smaller rooms in a ring.
        laps: Times round the loop (``round(frames * laps)`` frames at the same spacing; the
            frames of a later lap repeat the poses of the first). Only whole laps end where
            they started (``is_loop``); for a partial extra lap pass the loop frame to the SLAM
            simulator (``SlamSimConfig(loop_frame=frames - 1)``).
        width: Image width.
        height: Image height.
        fx: Focal length in pixels (fx = fy); default ``525 * width / 640``.
        noise: Apply the Kinect-like depth noise of ``noise.kinect_noise``.
        fps: Frame rate used for timestamps ``i / fps``.
    """

    is_loop = True

    def __init__(
        self,
        kind: str = "room",
        *,
        seed: int = 0,
        frames: int | None = None,
        rooms: int | None = None,
        laps: float = 1.0,
        width: int = 640,
        height: int = 480,
        fx: float | None = None,
        noise: bool = False,
        fps: float = 30.0,
    ) -> None:
        self.kind = kind
        self.seed = int(seed)
        self.scene: SyntheticScene = make_scene(kind, self.seed, rooms)
        n = int(frames if frames is not None else (200 if kind == "room" else 300))
        if n < 1:
            raise ValueError(f"frames must be >= 1, got {n}")
        if not laps >= 1.0:
            raise ValueError(f"laps must be >= 1, got {laps}")
        self.is_loop = float(laps).is_integer()
        self.name = f"synthetic/{self.scene.name}"
        f = float(fx) if fx is not None else 525.0 * width / 640.0
        self._intrinsics = Intrinsics(
            f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height)
        )
        self._poses_W_C = self.scene.path.poses(n, laps)
        self._timestamps_s = np.arange(len(self._poses_W_C), dtype=np.float64) / fps
        self.noise = bool(noise)
        self._caster = None
        self._mesh_path: Path | None = None

    @property
    def gt_mesh_path(self) -> Path:
        """The GT mesh as a PLY in the user cache dir (written on first access)."""
        if self._mesh_path is None:
            from ngm_service.datasets.cache import cache_key, user_cache_dir

            key = cache_key(self.scene.vertices, self.scene.faces, self.scene.face_material)
            path = user_cache_dir() / "synthetic" / f"{self.scene.name}-{key[:12]}.ply"
            if not path.exists():  # write then rename: concurrent readers never see half a file
                tmp = path.parent / f".{path.stem}.{os.getpid()}.{threading.get_ident()}.ply"
                self.scene.write_ply(tmp)
                tmp.replace(path)
            self._mesh_path = path
        return self._mesh_path

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if self._caster is None:
            self._caster = self.scene.raycaster()
        rgb, depth = self._caster.render(self._poses_W_C[i], self._intrinsics)
        if self.noise:
            depth = kinect_noise(depth, self.seed, i)
        return rgb, depth
