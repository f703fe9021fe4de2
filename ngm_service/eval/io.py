"""Loading meshes, trajectories and intrinsics for evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ngm_service.datasets.types import Intrinsics


def load_mesh(mesh_or_path):
    """A ``trimesh.Trimesh`` from a path (PLY, OBJ, ...) or an existing mesh (not copied).

    Meshes are loaded with ``process=False`` (no vertex merging), scenes are concatenated and
    quads triangulated by trimesh.
    """
    import trimesh

    if isinstance(mesh_or_path, trimesh.Trimesh):
        return mesh_or_path
    mesh = trimesh.load(Path(mesh_or_path), process=False, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{mesh_or_path}: not a triangle mesh")
    return mesh


def load_trajectory(path: str | Path) -> np.ndarray:
    """Camera-to-world poses ``[N, 4, 4]`` from a file.

    Formats: ``.npy`` holding ``[N, 4, 4]``; Redwood ``.log``; text with 16 numbers per line
    (row-major 4x4, the Replica ``traj.txt``) or 8 per line (TUM ``t tx ty tz qx qy qz qw``).
    """
    path = Path(path)
    if path.suffix == ".npy":
        poses = np.load(path).astype(np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"{path}: expected [N, 4, 4], got {poses.shape}")
        return poses
    if path.suffix == ".log":
        from ngm_service.datasets.redwood import read_log_trajectory

        return read_log_trajectory(path)[1]
    rows = [
        ln.split()
        for ln in path.read_text().splitlines()
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    width = {len(r) for r in rows}
    if width == {16}:
        return np.asarray(rows, dtype=np.float64).reshape(-1, 4, 4)
    if width == {8}:
        from ngm_service.datasets.tum import read_tum_trajectory

        return read_tum_trajectory(path)[1]
    raise ValueError(f"{path}: lines must hold 16 (4x4) or 8 (TUM) numbers, got {sorted(width)}")


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Intrinsics from JSON ``{fx, fy, cx, cy, width, height}`` or a Replica ``cam_params.json``
    (``{"camera": {w, h, fx, fy, cx, cy}}``, taken as written)."""
    d = json.loads(Path(path).read_text())
    if "camera" in d:
        c = d["camera"]
        d = {
            "fx": c["fx"],
            "fy": c["fy"],
            "cx": c["cx"],
            "cy": c["cy"],
            "width": c["w"],
            "height": c["h"],
        }
    return Intrinsics.from_dict(d)
