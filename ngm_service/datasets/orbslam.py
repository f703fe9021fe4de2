"""Player for the paper's ORB-SLAM2 recordings (``orbslam2_c2w.json``, ``orbslam2_pg.json``).

Formats (reference digest §8.1):

* ``orbslam2_c2w.json``: ``{"<t>": {"<kf>": [x, y, z, qx, qy, qz, qw], ..., "cur": [...]}}`` for
  every frame ``t``: the pose of every keyframe as estimated at ``t`` plus the current frame
  (``cur``, absent when tracking is lost). Camera-to-world, OpenCV camera, scalar-last
  quaternion. We stay in OpenCV (the reference converts to OpenGL; we do not). On duplicate keys
  the first occurrence wins, as in the reference.
* ``orbslam2_pg.json``: ``{"<t>": [{"KF": id, "LC": [ids], "CV": [ids], "WGT": [weights]}]}``,
  pose-graph snapshots at some frames.

Replay semantics (digest §8.2-8.3): at frame ``t`` a snapshot is accepted only when ``t`` itself
is a ``KF`` in it, otherwise the last accepted graph persists. Its essential graph has every KF
as a vertex and the loop (``LC``) edges plus covisibility (``CV``) edges of weight > 10 between
existing vertices; vertices without a pose in the frame-``t`` c2w entry are dropped. A vertex
that appears is a keyframe insertion (image of that frame, pose as of ``t``); a vertex that
disappears is a removal; a keyframe whose pose in the c2w entry changed is a pose update.
Frame ids are dataset frame indices; there are no timestamps (``t / fps`` is used).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ngm_service.datasets.base import Dataset
from ngm_service.datasets.events import FrameEvent, GraphUpdateEvent, PlannedKeyframe, Timeline
from ngm_service.datasets.se3 import pose_from_tq
from ngm_service.datasets.types import Frame, Intrinsics

#: Covisibility edges need a weight strictly above this (reference default).
ESSENTIAL_WEIGHT_THRESHOLD = 10


def _first_wins(pairs):
    out = {}
    for k, v in pairs:
        out.setdefault(k, v)
    return out


class OrbSlamRecording:
    """A parsed ORB-SLAM recording.

    Args:
        path: Folder with ``orbslam2_c2w.json`` and ``orbslam2_pg.json``.
        c2w_file: Name of the pose file.
        pg_file: Name of the pose-graph file.
    """

    def __init__(
        self,
        path: str | Path,
        c2w_file: str = "orbslam2_c2w.json",
        pg_file: str = "orbslam2_pg.json",
    ) -> None:
        self.root = Path(path).expanduser()
        raw = json.loads((self.root / c2w_file).read_text(), object_pairs_hook=_first_wins)
        self.n_frames = max(int(k) for k in raw) + 1
        self._kf_poses: list[dict[int, np.ndarray]] = [{} for _ in range(self.n_frames)]
        self.online_poses_W_C = np.full((self.n_frames, 4, 4), np.nan)
        for key, entry in raw.items():
            t = int(key)
            for name, vec in entry.items():
                v = np.asarray(vec, dtype=np.float64)
                T = pose_from_tq(v[:3], v[3:7])
                if name == "cur":
                    self.online_poses_W_C[t] = T
                else:
                    self._kf_poses[t][int(name)] = T
        pg_path = self.root / pg_file
        pg = {}
        if pg_path.exists():
            pg = json.loads(pg_path.read_text(), object_pairs_hook=_first_wins)
        self._snapshots = {int(k): v for k, v in pg.items()}

    def keyframe_poses_at(self, t: int) -> dict[int, np.ndarray]:
        """Every keyframe pose as estimated at frame ``t`` (c2w entry of ``t``)."""
        return self._kf_poses[t]

    def graphs(self):
        """Yield ``(t, vertices, edges, accepted_now)`` for every frame (see module doc)."""
        verts: set[int] = set()
        edges: list[tuple[int, int, str]] = []
        for t in range(self.n_frames):
            snap = self._snapshots.get(t)
            accepted = snap is not None and any(int(r["KF"]) == t for r in snap)
            if accepted:
                verts = {int(r["KF"]) for r in snap}
                found: set[tuple[int, int, str]] = set()
                for r in snap:
                    a = int(r["KF"])
                    for b in r.get("LC", []):
                        if int(b) in verts and int(b) != a:
                            found.add((min(a, int(b)), max(a, int(b)), "loop"))
                    for b, w in zip(r.get("CV", []), r.get("WGT", []), strict=False):
                        if w > ESSENTIAL_WEIGHT_THRESHOLD and int(b) in verts and int(b) != a:
                            found.add((min(a, int(b)), max(a, int(b)), "covis"))
                edges = sorted(found)
            posed = {v for v in verts if v in self._kf_poses[t]}
            yield t, posed, [e for e in edges if e[0] in posed and e[1] in posed], accepted

    def timeline(self, images: Dataset | None = None, fps: float = 30.0) -> Timeline:
        """The event timeline; keyframe images come from ``images`` (frame index = keyframe id).

        ``KeyframeEvent.T_W_C_gt`` is the image dataset's pose (its own world frame, not
        aligned to the SLAM world) when ``images`` is given, else None.
        """
        gt = None if images is None else np.asarray(images.poses_W_C)
        plan: list = []
        sent: dict[int, np.ndarray] = {}
        seq = 0
        for t, verts, edges, accepted in self.graphs():
            poses = self._kf_poses[t]
            for f in sorted(verts - sent.keys()):
                g = gt[f].copy() if gt is not None and f < len(gt) else None
                plan.append(PlannedKeyframe(f, f, poses[f].copy(), g))
                sent[f] = poses[f]
            removed = sorted(sent.keys() - verts)
            for r in removed:
                del sent[r]
            changed = {
                f: poses[f].copy()
                for f in sorted(verts & sent.keys())
                if not np.array_equal(poses[f], sent[f])
            }
            sent.update(changed)
            if changed or removed or accepted:
                seq += 1
                plan.append(GraphUpdateEvent(seq, changed, removed, list(edges)))
            plan.append(FrameEvent(t, t / fps, self.online_poses_W_C[t].copy()))
        return Timeline(images, plan, self.n_frames)


class OrbSlamDataset:
    """Frames of an image dataset, posed with ORB-SLAM's online (tracking) poses.

    Args:
        path: Folder with the recording; also searched for images.
        images: ``"auto"`` (Replica layout if ``traj.txt`` is there, TUM if ``rgb.txt``, Redwood
            if a ``.log``), ``"replica"``, ``"tum"``, ``"redwood"`` or ``"none"``.
        width: Passed to the Replica reader.
        height: Passed to the Replica reader.
        fps: Frame rate for timestamps.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        images: str = "auto",
        width: int | None = None,
        height: int | None = None,
        fps: float = 30.0,
    ) -> None:
        self.root = Path(path).expanduser()
        self.recording = OrbSlamRecording(self.root)
        self.name = f"orbslam/{self.root.name}"
        self.fps = float(fps)
        self.images = _open_images(self.root, images, width, height)
        if self.images is not None and len(self.images) < self.recording.n_frames:
            raise ValueError(f"{len(self.images)} images for {self.recording.n_frames} frames")

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the image dataset."""
        if self.images is None:
            raise FileNotFoundError(f"{self.root}: no images next to the recording")
        return self.images.intrinsics

    @property
    def poses_W_C(self) -> np.ndarray:
        """ORB-SLAM's online pose of every frame (NaN where tracking was lost)."""
        return self.recording.online_poses_W_C.copy()

    @property
    def gt_mesh_path(self) -> Path | None:
        """The image dataset's GT mesh, if any."""
        return None if self.images is None else self.images.gt_mesh_path

    def __len__(self) -> int:
        return self.recording.n_frames

    def __getitem__(self, i: int) -> Frame:
        if self.images is None:
            raise FileNotFoundError(f"{self.root}: no images next to the recording")
        frame = self.images[i]
        frame.T_W_C = self.recording.online_poses_W_C[frame.index].copy()
        frame.timestamp_s = frame.index / self.fps
        return frame

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def timeline(self) -> Timeline:
        """The recording's event timeline with images from this folder."""
        return self.recording.timeline(self.images, fps=self.fps)


def _open_images(root: Path, images: str, width, height) -> Dataset | None:
    if images == "auto":
        if (root / "traj.txt").exists():
            images = "replica"
        elif (root / "rgb.txt").exists():
            images = "tum"
        elif any(root.glob("*.log")):
            images = "redwood"
        else:
            images = "none"
    if images == "none":
        return None
    if images == "replica":
        from ngm_service.datasets.replica import ReplicaDataset

        return ReplicaDataset(root, width=width, height=height)
    if images == "tum":
        from ngm_service.datasets.tum import TumDataset

        return TumDataset(root)
    if images == "redwood":
        from ngm_service.datasets.redwood import RedwoodDataset

        return RedwoodDataset(root)
    raise ValueError(f"images must be auto, replica, tum, redwood or none, got {images!r}")
