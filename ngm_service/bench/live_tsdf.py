"""The TSDF baseline of ``ngm-bench live``: the same keyframes, fused at the sensor rate.

Open3D TSDF (:mod:`ngm_service.bench.baselines.fusion`) integrates every keyframe the service
got, with the pose the service got, when its frame is due at the stream's rate (frame ``i`` at
``i / rate`` seconds), so ``integrate_ms_per_keyframe`` says whether it keeps up with a live
stream. It runs after the service has stopped: run beside it, it would take the service's CPU.

With ``drift-closed`` poses the volume fused as the keyframes came (drifted poses) is what a TSDF
shows after the loop closure (``f1_5cm_ghosted``: fused geometry cannot move); the reported map
(``f1_5cm``) is the full re-integration of every keyframe at its corrected pose, which is what a
TSDF user must run after a loop closure (``reintegrate_s`` = integration + extraction).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

METRIC_KEYS = ("f1_5cm", "acc_ratio_5cm", "comp_ratio_5cm", "acc_cm", "comp_cm")
"""The paper-protocol numbers every live mesh is reported with."""

Evaluate = Callable[[np.ndarray, np.ndarray], dict[str, Any]]
"""``(vertices_W, faces) -> metrics`` against the scene's GT mesh."""


def _pace(t0: float, due_s: float) -> None:
    delay = t0 + due_s - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def run_tsdf_live(
    keyframes: list[Any],
    final_poses: dict[int, np.ndarray] | None,
    evaluate: Evaluate,
    rate_hz: float | None,
    voxel_m: float = 0.02,
) -> dict[str, Any]:
    """Fuse the stream's keyframes at the sensor rate, extract, evaluate.

    Args:
        keyframes: The stream's keyframe events (``keyframe_id`` = frame index, ``frame`` with
            the image and the pose sent to the service), in stream order.
        final_poses: ``keyframe_id -> T_W_C`` after the loop closure's graph update (None: no
            graph update; the fused volume is the final map).
        evaluate: Scores a mesh against the GT mesh.
        rate_hz: Frame rate of the stream (None or 0: as fast as possible).
        voxel_m: TSDF voxel size (truncation 4 voxels).

    Returns:
        ``voxel_m``, the paper metrics of the final map, ``integrate_ms_per_keyframe``
        (median), ``extract_s``, ``vertices``, ``keyframes``, ``paced_hz``; with a graph update
        also ``f1_5cm_ghosted`` and ``reintegrate_s``.
    """
    from ngm_service.bench.baselines.fusion import TsdfConfig, TsdfFusion, fuse

    cfg = TsdfConfig(voxel_m=float(voxel_m))
    fusion = TsdfFusion(cfg)
    t0 = time.perf_counter()
    for ev in keyframes:
        if rate_hz:
            _pace(t0, ev.keyframe_id / rate_hz)
        f = ev.frame
        fusion.integrate(f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    live = fusion.extract()
    out: dict[str, Any] = {
        "voxel_m": cfg.voxel_m,
        "keyframes": live.n_frames,
        "paced_hz": rate_hz or None,
        "integrate_ms_per_keyframe": 1e3 * float(np.median(live.frame_s)) if live.frame_s else None,
        "integrate_ms_max": 1e3 * float(np.max(live.frame_s)) if live.frame_s else None,
        "extract_s": live.extract_s,
    }
    final = live
    if final_poses is not None:
        ghosted = _scores(live.mesh, evaluate)
        out["f1_5cm_ghosted"] = ghosted["f1_5cm"]
        out["ghosted"] = ghosted
        frames = [
            (ev.frame.rgb, ev.frame.depth_m, ev.frame.intrinsics, final_poses[ev.keyframe_id])
            for ev in keyframes
            if ev.keyframe_id in final_poses
        ]
        final = fuse(frames, cfg)
        out["reintegrate_s"] = final.total_s
    out.update(_scores(final.mesh, evaluate))
    out["vertices"] = len(final.mesh.vertices)
    return out


def _scores(mesh: Any, evaluate: Evaluate) -> dict[str, Any]:
    metrics = evaluate(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    return {k: metrics.get(k) for k in METRIC_KEYS}
