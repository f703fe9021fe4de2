"""Classical baseline: TSDF fusion with Open3D's ``ScalableTSDFVolume``, then marching cubes.

The fusion core (:class:`TsdfConfig`, :class:`TsdfFusion`, :func:`fuse`, :class:`TsdfResult`)
lives in :mod:`.fusion` and is re-exported here. It sees exactly the frames and poses it is
given: :class:`~ngm_service.datasets.types.Frame` objects or ``(rgb, depth_m, intrinsics,
T_W_C)`` tuples.

Loop closures: :class:`LoopClosureTsdf` integrates each keyframe once with the pose known at the
time (drifted before the closure). A pose-graph update does not move what is already fused, so
the map keeps the ghosting; :meth:`LoopClosureTsdf.reintegrate` (or :func:`reintegrate`) is the
classical fix, a full re-integration of every keyframe with the corrected poses, and its time is
the cost to compare with the neural map's immediate update.

CLI: ``python -m ngm_service.bench.baselines.tsdf --scene SPEC [--voxel 0.02 ...] --json``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ngm_service.bench.baselines.fusion import (
    FrameLike,
    TsdfConfig,
    TsdfFusion,
    TsdfResult,
    as_tuple,
    fuse,
    open3d_module,
)
from ngm_service.datasets.types import Frame, Intrinsics

__all__ = [
    "FrameLike",
    "LoopClosureTsdf",
    "TsdfConfig",
    "TsdfFusion",
    "TsdfResult",
    "as_tuple",
    "fuse",
    "main",
    "open3d_module",
    "reintegrate",
]


def _corrected(
    frames: Sequence[FrameLike], poses: Sequence[np.ndarray] | Mapping[int, np.ndarray]
) -> list[FrameLike]:
    """Replace each frame's pose: by position for a sequence, by ``Frame.index`` for a mapping."""
    out: list[FrameLike] = []
    for pos, frame in enumerate(frames):
        rgb, depth_m, intrinsics, T_W_C = as_tuple(frame)
        if isinstance(poses, Mapping):
            key = frame.index if isinstance(frame, Frame) else pos
            T_W_C = poses.get(key, T_W_C)
        else:
            T_W_C = poses[pos]
        out.append((rgb, depth_m, intrinsics, np.asarray(T_W_C, dtype=np.float64)))
    return out


def reintegrate(
    frames: Sequence[FrameLike],
    corrected_poses: Sequence[np.ndarray] | Mapping[int, np.ndarray],
    config: TsdfConfig | None = None,
) -> TsdfResult:
    """Full re-integration after a loop closure: a fresh volume, every frame, corrected poses.

    Args:
        frames: The frames fused so far (their own poses are ignored where a correction exists).
        corrected_poses: One 4x4 pose per frame (same order), or ``{Frame.index: T_W_C}``;
            frames missing from a mapping keep their pose.
        config: Fusion parameters.

    Returns:
        The consistent mesh; ``total_s`` is the time to it (integration plus extraction).
    """
    if not isinstance(corrected_poses, Mapping) and len(corrected_poses) != len(frames):
        raise ValueError(f"{len(corrected_poses)} poses for {len(frames)} frames")
    return fuse(_corrected(frames, corrected_poses), config)


class LoopClosureTsdf:
    """TSDF over keyframes that may be corrected later, as a classical mapper would run it."""

    def __init__(self, config: TsdfConfig | None = None) -> None:
        """Create an empty map.

        Args:
            config: Fusion parameters.
        """
        self.config = config or TsdfConfig()
        self._fusion = TsdfFusion(self.config)
        self._keyframes: dict[int, tuple[np.ndarray, np.ndarray, Intrinsics, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._keyframes)

    def add_keyframe(self, keyframe_id: int, frame: FrameLike) -> float:
        """Integrate a keyframe with its current (possibly drifted) pose and keep its images.

        Returns:
            The integration time of this keyframe in seconds.
        """
        data = as_tuple(frame)
        self._keyframes[int(keyframe_id)] = data
        return self._fusion.integrate(*data)

    def update_poses(self, poses: Mapping[int, np.ndarray], removed: Iterable[int] = ()) -> None:
        """Record a pose-graph update; the fused volume is NOT changed (ghosting stays).

        Args:
            poses: ``keyframe_id -> T_W_C`` (ids not added here are ignored).
            removed: Keyframe ids to leave out of the next re-integration.
        """
        for kf_id, T_W_C in poses.items():
            if int(kf_id) in self._keyframes:
                rgb, depth_m, intrinsics, _ = self._keyframes[int(kf_id)]
                T = np.asarray(T_W_C, dtype=np.float64)
                self._keyframes[int(kf_id)] = (rgb, depth_m, intrinsics, T)
        for kf_id in removed:
            self._keyframes.pop(int(kf_id), None)

    def mesh(self) -> TsdfResult:
        """The current mesh of the incrementally fused volume (ghosted after a closure)."""
        return self._fusion.extract()

    def reintegrate(self) -> TsdfResult:
        """Rebuild the volume from every keyframe with its latest pose, timed.

        The rebuilt volume replaces the incremental one, so later keyframes fuse into it.

        Returns:
            The consistent mesh; ``n_frames``/``integrate_s``/``extract_s`` cover only the
            re-integration, so ``total_s`` is the cost of the closure.
        """
        fusion = TsdfFusion(self.config)
        fusion.integrate_all(self._keyframes.values())
        result = fusion.extract()
        self._fusion = fusion
        return result


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; see :mod:`ngm_service.bench.baselines.runs` for the arguments."""
    from ngm_service.bench.baselines.runs import main as runs_main

    return runs_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
