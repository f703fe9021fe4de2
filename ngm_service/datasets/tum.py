"""TUM RGB-D sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``), or one image pair.

Each colour image is paired with the depth image nearest in time, and then with the nearest
ground-truth pose, both within ``max_dt_s`` (0.02 s, as TUM's ``associate.py``); a depth image
is used at most once, and colour images without a partner are dropped. Depth PNGs are uint16
``metres * 5000``. ``groundtruth.txt`` rows are ``t tx ty tz qx qy qz qw``, the pose of the
colour camera's optical frame in the world (OpenCV axes). Without ``groundtruth.txt`` poses are
NaN. Intrinsics: the published calibration of freiburg1/2/3 when the folder name says which,
else the ROS default 525 / 319.5 / 239.5; override with ``fx, fy, cx, cy``.

A folder without ``rgb.txt`` that holds exactly one ``*color*``/``*rgb*`` and one ``*depth*``
PNG (such as Open3D's ``TUM_color.png``/``TUM_depth.png``) is read as a single frame at the
identity pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngm_service.datasets.base import SequenceDataset, select_indices
from ngm_service.datasets.se3 import pose_from_tq
from ngm_service.datasets.types import Intrinsics

#: Published TUM RGB-D colour intrinsics (fx, fy, cx, cy) at 640x480.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


def read_tum_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read ``timestamp filename`` lines (``#`` comments skipped)."""
    stamps, names = [], []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        stamps.append(float(parts[0]))
        names.append(parts[1])
    return np.asarray(stamps, dtype=np.float64), names


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(timestamps [N], T_W_C [N, 4, 4])``."""
    rows = [
        [float(x) for x in line.split()[:8]]
        for line in Path(path).read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    data = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    return data[:, 0], pose_from_tq(data[:, 1:4], data[:, 4:8])


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt_s: float, unique: bool) -> np.ndarray:
    """Index into ``t_b`` of the nearest stamp for each of ``t_a`` (-1 if none within max_dt).

    Args:
        t_a: Query timestamps.
        t_b: Candidate timestamps (any order).
        max_dt_s: Largest accepted time difference.
        unique: Use each ``t_b`` at most once, keeping its closest ``t_a``.

    Returns:
        int64 ``[len(t_a)]`` indices.
    """
    t_a, t_b = np.asarray(t_a, np.float64), np.asarray(t_b, np.float64)
    out = np.full(len(t_a), -1, dtype=np.int64)
    if len(t_b) == 0 or len(t_a) == 0:
        return out
    order = np.argsort(t_b)
    sb = t_b[order]
    j = (
        np.clip(np.searchsorted(sb, t_a), 1, len(sb) - 1)
        if len(sb) > 1
        else np.zeros(len(t_a), dtype=np.int64)
    )
    cand = np.stack([j - 1, j], axis=1) if len(sb) > 1 else j[:, None]
    dt = np.abs(sb[cand] - t_a[:, None])
    best = cand[np.arange(len(t_a)), np.argmin(dt, axis=1)]
    best_dt = np.abs(sb[best] - t_a)
    ok = best_dt <= max_dt_s
    out[ok] = order[best[ok]]
    if unique:
        claimed: dict[int, int] = {}
        for i in np.argsort(best_dt):
            b = int(out[i])
            if b < 0:
                continue
            if b in claimed:
                out[i] = -1
            else:
                claimed[b] = int(i)
    return out


class TumDataset(SequenceDataset):
    """A TUM RGB-D sequence, or a single colour/depth pair (see module doc).

    Args:
        path: Sequence folder.
        stride: Keep every ``stride``-th associated frame.
        max_frames: Keep at most this many frames.
        max_dt_s: Association tolerance in seconds.
        fx, fy, cx, cy: Intrinsics overrides (pixels).
        depth_scale: Depth PNG units per metre.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        stride: int = 1,
        max_frames: int | None = None,
        max_dt_s: float = 0.02,
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        depth_scale: float = 5000.0,
    ) -> None:
        self.root = Path(path).expanduser()
        self.name = f"tum/{self.root.name}"
        self.depth_scale = float(depth_scale)
        if (self.root / "rgb.txt").exists():
            rgb_paths, depth_paths, stamps, poses = self._read_sequence(max_dt_s)
        else:
            rgb_paths, depth_paths = self._find_pair()
            stamps, poses = np.zeros(1), np.eye(4)[None]
        keep = select_indices(len(rgb_paths), stride, max_frames)
        self._rgb_paths = [rgb_paths[i] for i in keep]
        self._depth_paths = [depth_paths[i] for i in keep]
        self._timestamps_s = stamps[keep]
        self._poses_W_C = poses[keep]
        key = next((k for k in TUM_INTRINSICS if k in str(self.root.resolve())), "default")
        dfx, dfy, dcx, dcy = TUM_INTRINSICS[key]
        width, height = 640, 480
        if self._rgb_paths:
            from PIL import Image

            with Image.open(self._rgb_paths[0]) as im:
                width, height = im.size
        self._intrinsics = Intrinsics(
            fx=fx if fx is not None else dfx,
            fy=fy if fy is not None else dfy,
            cx=cx if cx is not None else dcx,
            cy=cy if cy is not None else dcy,
            width=width,
            height=height,
        )

    def _read_sequence(self, max_dt_s: float):
        t_rgb, rgb_names = read_tum_list(self.root / "rgb.txt")
        t_depth, depth_names = read_tum_list(self.root / "depth.txt")
        j = associate(t_rgb, t_depth, max_dt_s, unique=True)
        gt_file = self.root / "groundtruth.txt"
        if gt_file.exists():
            t_gt, T_gt = read_tum_trajectory(gt_file)
            g = associate(t_rgb, t_gt, max_dt_s, unique=False)
            ok = (j >= 0) & (g >= 0)
        else:
            T_gt, g = np.full((1, 4, 4), np.nan), np.zeros(len(t_rgb), dtype=np.int64)
            ok = j >= 0
        idx = np.flatnonzero(ok)
        rgb_paths = [self.root / rgb_names[i] for i in idx]
        depth_paths = [self.root / depth_names[j[i]] for i in idx]
        return rgb_paths, depth_paths, t_rgb[idx], T_gt[g[idx]]

    def _find_pair(self):
        pngs = sorted(self.root.glob("*.png"))
        color = [p for p in pngs if "color" in p.name.lower() or "rgb" in p.name.lower()]
        depth = [p for p in pngs if "depth" in p.name.lower()]
        if len(color) != 1 or len(depth) != 1:
            raise FileNotFoundError(
                f"{self.root}: no rgb.txt and not exactly one colour and one depth PNG"
            )
        return color, depth

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        from PIL import Image

        with Image.open(self._rgb_paths[i]) as im:
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
        with Image.open(self._depth_paths[i]) as im:
            depth = np.asarray(im).astype(np.float32) / np.float32(self.depth_scale)
        return rgb, depth
