"""Redwood / Augmented ICL-NUIM sequences: ``color/``, ``depth/`` and a ``.log`` trajectory.

A ``.log`` file holds one block per frame: a metadata line ``id id n`` (the first integer is the
frame index) followed by four lines of the 4x4 camera-to-world pose (OpenCV axes). Depth PNGs are
uint16 millimetres. Intrinsics come from ``camera_primesense.json`` (Open3D's
``PinholeCameraIntrinsic`` JSON: ``width``, ``height`` and a column-major ``intrinsic_matrix``)
when present, else the PrimeSense default fx = fy = 525, cx = 319.5, cy = 239.5. Colour and depth
files are paired by ``rgbd.match`` (``depth/x.png color/y.jpg`` lines) when present, else by
sorted order.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ngm_service.datasets.base import SequenceDataset, select_indices
from ngm_service.datasets.types import Intrinsics


def read_log_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a Redwood ``.log``: ``(frame_ids [N] int64, T_W_C [N, 4, 4] float64)``."""
    lines = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise ValueError(f"{path}: expected blocks of 5 lines, got {len(lines)} lines")
    ids = np.array([int(lines[i][0]) for i in range(0, len(lines), 5)], dtype=np.int64)
    poses = np.array(
        [[[float(x) for x in lines[i + r]] for r in range(1, 5)] for i in range(0, len(lines), 5)],
        dtype=np.float64,
    ).reshape(-1, 4, 4)
    return ids, poses


def write_log_trajectory(path: str | Path, T_W_C: np.ndarray) -> None:
    """Write poses ``[N, 4, 4]`` as a Redwood ``.log`` (metadata ``i i i+1``)."""
    with open(path, "w") as f:
        for i, T in enumerate(np.asarray(T_W_C, dtype=np.float64)):
            f.write(f"{i} {i} {i + 1}\n")
            for row in T:
                f.write(" ".join(repr(float(x)) for x in row) + "\n")


def read_open3d_intrinsics(path: str | Path) -> Intrinsics:
    """Intrinsics from Open3D's ``PinholeCameraIntrinsic`` JSON (column-major 3x3)."""
    d = json.loads(Path(path).read_text())
    K = np.asarray(d["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
    return Intrinsics(
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2],
        cy=K[1, 2],
        width=int(d["width"]),
        height=int(d["height"]),
    )


class RedwoodDataset(SequenceDataset):
    """A Redwood-style RGB-D sequence with a ``.log`` trajectory.

    Args:
        path: Folder holding ``color/``, ``depth/`` and the ``.log``.
        stride: Keep every ``stride``-th frame.
        max_frames: Keep at most this many frames.
        log: Trajectory file name inside ``path``; default ``trajectory.log``, else the only
            ``*.log``.
        depth_scale: Depth PNG units per metre (1000: millimetres).
        fps: Frame rate used for timestamps ``frame_id / fps``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        stride: int = 1,
        max_frames: int | None = None,
        log: str | None = None,
        depth_scale: float = 1000.0,
        fps: float = 30.0,
    ) -> None:
        self.root = Path(path).expanduser()
        self.name = f"redwood/{self.root.name}"
        self.depth_scale = float(depth_scale)
        log_path = self._find_log(log)
        frame_ids, poses = read_log_trajectory(log_path)
        color, depth = self._pair_images()
        if len(frame_ids) and frame_ids.max() >= len(color):
            raise ValueError(f"{log_path} names frame {frame_ids.max()}, only {len(color)} images")
        keep = select_indices(len(frame_ids), stride, max_frames)
        self._color = [color[frame_ids[i]] for i in keep]
        self._depth = [depth[frame_ids[i]] for i in keep]
        self._poses_W_C = poses[keep]
        self._timestamps_s = frame_ids[keep].astype(np.float64) / fps
        cam = self.root / "camera_primesense.json"
        if cam.exists():
            self._intrinsics = read_open3d_intrinsics(cam)
        else:
            self._intrinsics = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)

    def _find_log(self, log: str | None) -> Path:
        if log is not None:
            return self.root / log
        if (self.root / "trajectory.log").exists():
            return self.root / "trajectory.log"
        logs = sorted(self.root.glob("*.log"))
        if len(logs) != 1:
            raise FileNotFoundError(f"{self.root}: need trajectory.log or exactly one *.log")
        return logs[0]

    def _pair_images(self) -> tuple[list[Path], list[Path]]:
        match = self.root / "rgbd.match"
        if match.exists():
            pairs = [ln.split() for ln in match.read_text().splitlines() if ln.strip()]
            return [self.root / c for _, c in pairs], [self.root / d for d, _ in pairs]
        color = sorted((self.root / "color").glob("*.*"))
        depth = sorted((self.root / "depth").glob("*.png"))
        if len(color) != len(depth):
            raise ValueError(f"{self.root}: {len(color)} colour vs {len(depth)} depth images")
        return color, depth

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        from PIL import Image

        with Image.open(self._color[i]) as im:
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
        with Image.open(self._depth[i]) as im:
            depth = np.asarray(im).astype(np.float32) / np.float32(self.depth_scale)
        return rgb, depth
