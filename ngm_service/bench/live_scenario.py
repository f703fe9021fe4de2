"""The stream of ``ngm-bench live``: a scene's simulated SLAM timeline with its images in memory.

Every keyframe image is rendered (synthetic, re-rendered Replica: from the on-disk render cache
when present) or decoded before the stream starts, so that replaying it costs no more CPU than
a camera driver would and the service gets the cores it would get live.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class LiveScenario:
    """A scene's stream, with every keyframe image already in memory.

    Attributes:
        dataset: The dataset (GT mesh, GT poses, intrinsics).
        events: The timeline's events in order, keyframe images loaded.
        keyframes: The keyframe events of ``events``.
        final_poses: Keyframe poses after the last graph update (None without one).
        n_frames: Frames streamed.
        load_s: Seconds spent rendering/decoding the keyframe images.
    """

    dataset: Any
    events: list[Any]
    keyframes: list[Any]
    final_poses: dict[int, np.ndarray] | None
    n_frames: int
    load_s: float


def prepare_scenario(
    spec: str,
    poses: str,
    keyframe_every: int,
    seed: int,
    keyframe_trans_m: float | None = None,
    keyframe_rot_deg: float | None = None,
) -> LiveScenario:
    """Open ``spec``, simulate the SLAM front-end and load every keyframe image.

    Keyframes: every ``keyframe_every`` frames and whenever the camera moved
    ``keyframe_trans_m`` or turned ``keyframe_rot_deg`` since the last one (None: no such
    threshold).

    Raises:
        ValueError: The scene has no GT mesh, or ``poses`` is unknown.
    """
    from ngm_service.datasets import open_dataset
    from ngm_service.datasets.events import GraphUpdateEvent, KeyframeEvent
    from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam

    ds = open_dataset(spec)
    if ds.gt_mesh_path is None:  # also writes a synthetic scene's PLY now, not mid-stream
        raise ValueError(f"{spec!r} has no ground-truth mesh to evaluate against")
    n = len(ds)
    if poses == "gt":
        cfg = SlamSimConfig(
            keyframe_every=keyframe_every,
            keyframe_trans_m=keyframe_trans_m,
            keyframe_rot_deg=keyframe_rot_deg,
            seed=seed,
            drift_trans_m_per_m=0.0,
            drift_yaw_deg_per_m=0.0,
            loop_frame=-1,
            correction="gt",
        )
    elif poses == "drift-closed":
        n_kf = -(-n // keyframe_every)
        gap = max(1, min(SlamSimConfig.min_loop_gap, n_kf // 2))  # short test scenes
        cfg = SlamSimConfig(
            keyframe_every=keyframe_every,
            keyframe_trans_m=keyframe_trans_m,
            keyframe_rot_deg=keyframe_rot_deg,
            seed=seed,
            loop_frame=n - 1,
            min_loop_gap=gap,
            correction="gt",
        )
    else:
        raise ValueError(f"poses must be gt or drift-closed, got {poses!r}")
    timeline = simulate_slam(ds, cfg)
    t0 = time.perf_counter()
    events = list(timeline.iter_events(load_frames=True))
    load_s = time.perf_counter() - t0
    final = None
    if any(isinstance(e, GraphUpdateEvent) for e in events):
        table = timeline.keyframes
        pairs = zip(table.ids, table.T_W_C_final, strict=True)
        final = {int(k): T for k, T in pairs if np.isfinite(T).all()}  # removed ones are NaN
    keyframes = [e for e in events if isinstance(e, KeyframeEvent)]
    return LiveScenario(ds, events, keyframes, final, n, load_s)
