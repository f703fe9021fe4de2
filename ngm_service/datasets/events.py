"""SLAM event timelines: what a SLAM front-end tells the mapper, frame by frame.

Both the SLAM simulator (``slam_sim``) and the ORB-SLAM recording player (``orbslam``) produce a
:class:`Timeline`. Per frame, events come in this order: the :class:`KeyframeEvent` of a
keyframe inserted at that frame (if any), then a :class:`GraphUpdateEvent` (if the pose graph
changed), then the :class:`FrameEvent` with the tracking pose. Keyframe ids are the dataset
frame indices of the keyframes. Poses are 4x4 float64 ``T_W_C`` in the SLAM world frame, OpenCV
camera convention. A timeline is deterministic and can be iterated any number of times; images
are loaded (or rendered) only while iterating, one keyframe at a time.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from ngm_service.datasets.base import Dataset
from ngm_service.datasets.types import Frame


@dataclass
class FrameEvent:
    """The tracking pose of one frame (best effort, like the wire ``FrameMsg``).

    Attributes:
        frame_index: Dataset frame index.
        timestamp_s: Frame time, seconds.
        T_W_C: Tracked camera-to-world pose (with the SLAM system's drift); NaN when lost.
    """

    frame_index: int
    timestamp_s: float
    T_W_C: np.ndarray


@dataclass
class KeyframeEvent:
    """A keyframe insertion.

    Attributes:
        keyframe_id: Keyframe id (= its dataset frame index).
        frame: The RGB-D frame, with ``frame.T_W_C`` set to the SLAM pose at insertion (drifted);
            None when the timeline was iterated with ``load_frames=False``.
        T_W_C_gt: Ground-truth pose of that frame, or None when unknown.
    """

    keyframe_id: int
    frame: Frame | None
    T_W_C_gt: np.ndarray | None


@dataclass
class GraphUpdateEvent:
    """A pose-graph change: new poses of existing keyframes and removed keyframes.

    Attributes:
        seq: Strictly increasing update number, starting at 1.
        poses: ``keyframe_id -> T_W_C`` for every keyframe whose pose is (re)stated.
        removed: Keyframe ids deleted by the SLAM system.
        edges: ``(id_a, id_b, kind)`` with kind ``"odom"``, ``"loop"`` or ``"covis"``.
    """

    seq: int
    poses: dict[int, np.ndarray]
    removed: list[int] = field(default_factory=list)
    edges: list[tuple[int, int, str]] = field(default_factory=list)


Event = FrameEvent | KeyframeEvent | GraphUpdateEvent


@dataclass
class KeyframeTable:
    """All keyframes of a timeline, available without loading any image.

    Attributes:
        ids: ``[K]`` keyframe ids (frame indices), in insertion order.
        T_W_C_inserted: ``[K, 4, 4]`` pose sent with each insertion (drifted).
        T_W_C_gt: ``[K, 4, 4]`` ground truth (NaN where unknown).
        T_W_C_final: ``[K, 4, 4]`` pose after the last graph update (NaN if removed).
    """

    ids: np.ndarray
    T_W_C_inserted: np.ndarray
    T_W_C_gt: np.ndarray
    T_W_C_final: np.ndarray


@dataclass
class PlannedKeyframe:
    """A keyframe insertion in a timeline's plan: which frame to load and the pose to send.

    Attributes:
        keyframe_id: Keyframe id.
        frame_index: Dataset index of its image.
        T_W_C: SLAM pose at insertion.
        T_W_C_gt: Ground truth, or None.
    """

    keyframe_id: int
    frame_index: int
    T_W_C: np.ndarray
    T_W_C_gt: np.ndarray | None


class Timeline:
    """A replayable, lazily loaded sequence of SLAM events.

    Args:
        dataset: Where keyframe images come from (``dataset[frame_index]``).
        plan: The events, with keyframes as :class:`PlannedKeyframe` (no image yet).
        n_frames: Number of frames covered.
    """

    def __init__(self, dataset: Dataset | None, plan: list, n_frames: int) -> None:
        self._dataset = dataset
        self._plan = plan
        self.n_frames = int(n_frames)

    def __len__(self) -> int:
        return len(self._plan)

    def __iter__(self) -> Iterator[Event]:
        return self.iter_events(load_frames=True)

    def iter_events(self, load_frames: bool = True) -> Iterator[Event]:
        """Yield the events in order; keyframe images are loaded only when ``load_frames``."""
        for item in self._plan:
            if isinstance(item, PlannedKeyframe):
                frame = None
                if load_frames:
                    if self._dataset is None:
                        raise RuntimeError("this timeline has no image source")
                    frame = self._dataset[item.frame_index]
                    frame.T_W_C = item.T_W_C.copy()
                gt = None if item.T_W_C_gt is None else item.T_W_C_gt.copy()
                yield KeyframeEvent(item.keyframe_id, frame, gt)
            else:
                yield item

    @property
    def graph_updates(self) -> list[GraphUpdateEvent]:
        """All graph updates, in order."""
        return [e for e in self._plan if isinstance(e, GraphUpdateEvent)]

    @property
    def keyframes(self) -> KeyframeTable:
        """Every keyframe's inserted, ground-truth and final pose (no image loading)."""
        stubs = [e for e in self._plan if isinstance(e, PlannedKeyframe)]
        ids = np.array([s.keyframe_id for s in stubs], dtype=np.int64)
        ins = np.array([s.T_W_C for s in stubs]).reshape(-1, 4, 4)
        nan = np.full((4, 4), np.nan)
        gt = np.array([nan if s.T_W_C_gt is None else s.T_W_C_gt for s in stubs]).reshape(-1, 4, 4)
        final = {int(i): T for i, T in zip(ids, ins, strict=True)}
        for upd in self.graph_updates:
            final.update({int(k): v for k, v in upd.poses.items() if int(k) in final})
            for r in upd.removed:
                final[int(r)] = nan
        fin = np.array([final[int(i)] for i in ids]).reshape(-1, 4, 4)
        return KeyframeTable(ids=ids, T_W_C_inserted=ins, T_W_C_gt=gt, T_W_C_final=fin)
