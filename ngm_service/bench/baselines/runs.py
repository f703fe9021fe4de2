"""TSDF baseline runs: quality with given poses, and the loop-closure scenario with drift.

Both evaluate with :func:`ngm_service.eval.evaluate_mesh` (the paper's protocol) against the
dataset's GT mesh, culled by the trajectory of the frames that were fused, and return JSON-ready
records (``kind`` ``tsdf``; fields listed in ``docs/baselines.md``) that the CLI prints and,
with ``--record``, appends to ``benchmarks/results/<date>-tsdf.json``.

CLI::

    python -m ngm_service.bench.baselines.tsdf --scene SPEC [--voxel 0.02 ...] [--loop] --json
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.bench.baselines.results import (
    DEFAULT_RESULTS_DIR,
    append_result,
    current_command,
)
from ngm_service.bench.baselines.tsdf import (
    LoopClosureTsdf,
    TsdfConfig,
    TsdfResult,
    fuse,
    open3d_module,
)
from ngm_service.datasets.types import Frame, Intrinsics


def _evaluate(
    result: TsdfResult, gt_mesh_path: Path, poses_W_C: np.ndarray, intrinsics: Intrinsics, **kw
) -> dict[str, Any]:
    """Paper-protocol metrics of a fused mesh (scalars only) plus the evaluation time."""
    from ngm_service.eval import evaluate_mesh

    if len(result.mesh.faces) == 0:
        return {"f1_5cm": 0.0, "eval_error": "empty mesh"}
    t0 = time.perf_counter()
    metrics = evaluate_mesh(
        result.mesh, str(gt_mesh_path), trajectory_W_C=poses_W_C, intrinsics=intrinsics, **kw
    )
    out = {k: v for k, v in dict(metrics).items() if isinstance(v, int | float | str | bool)}
    out["eval_s"] = round(time.perf_counter() - t0, 3)
    return out


def _runtime() -> dict[str, Any]:
    """Open3D version and OpenMP settings (they change the TSDF timings)."""
    o3d = open3d_module()
    return {
        "open3d": o3d.__version__,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }


def _open(spec: str) -> Any:
    from ngm_service.datasets.spec import open_dataset

    ds = open_dataset(spec)
    if ds.gt_mesh_path is None:
        raise ValueError(f"{spec!r} has no ground-truth mesh to evaluate against")
    return ds


def run_tsdf_quality(
    spec: str,
    voxel_sizes: Sequence[float] = (0.01, 0.02, 0.04),
    keyframe_every: int = 10,
    samples: int = 200_000,
    *,
    max_frames: int | None = None,
    depth_trunc_m: float = 5.0,
    seed: int = 0,
    record: bool = False,
    results_dir: Path = DEFAULT_RESULTS_DIR,
    command: str | None = None,
) -> list[dict[str, Any]]:
    """Fuse every ``keyframe_every``-th frame with its dataset (GT) pose at each voxel size.

    Args:
        spec: Dataset spec (``replica:PATH``, ``synthetic:room?...``).
        voxel_sizes: Voxel sizes in metres; ``sdf_trunc`` is 4 x voxel.
        keyframe_every: Use frames ``0, N, 2N, ...``.
        samples: Points sampled per mesh by the evaluation.
        max_frames: Use at most this many frames (after the stride).
        depth_trunc_m: Depth beyond this is ignored.
        seed: Evaluation sampling seed.
        record: Append each record to ``results_dir`` (kind ``tsdf``).
        results_dir: Where records go.
        command: The command to record (default: this process's command line).

    Returns:
        One record per voxel size: config, timings, metrics (``f1_5cm``, ``acc_cm``, ...).
    """
    ds = _open(spec)
    idx = list(range(0, len(ds), max(1, int(keyframe_every))))[:max_frames]
    t0 = time.perf_counter()
    frames: list[Frame] = [ds[i] for i in idx]
    load_s = time.perf_counter() - t0
    poses = np.array([f.T_W_C for f in frames])
    out = []
    for voxel in voxel_sizes:
        res = fuse(frames, TsdfConfig(voxel_m=float(voxel), depth_trunc_m=depth_trunc_m))
        rec: dict[str, Any] = {
            "method": "tsdf",
            "mode": "quality",
            "poses": "gt",
            "scene": spec,
            "dataset": ds.name,
            "keyframe_every": keyframe_every,
            "device": "cpu",
            **_runtime(),
            **res.timings(),
            "ms_per_frame": round(res.integrate_ms_per_frame, 3),
            "load_s": round(load_s, 2),
        }
        rec.update(
            _evaluate(res, ds.gt_mesh_path, poses, frames[0].intrinsics, samples=samples, seed=seed)
        )
        if command:
            rec["command"] = command
        if record:
            append_result("tsdf", rec, results_dir)
        out.append(rec)
    return out


def run_tsdf_loop(
    spec: str,
    voxel_m: float = 0.02,
    slam: Any = None,
    samples: int = 200_000,
    *,
    series_points: int = 3,
    depth_trunc_m: float = 5.0,
    seed: int = 0,
    record: bool = False,
    results_dir: Path = DEFAULT_RESULTS_DIR,
    command: str | None = None,
) -> list[dict[str, Any]]:
    """TSDF through a simulated SLAM run with drift and one loop closure.

    Keyframes are fused once with their drifted pose (a classical incremental mapper). At the
    graph update the fused volume stays as it is (ghosting: F1 right after the update equals
    F1 before it); then every keyframe so far is re-integrated with the corrected poses, timed.
    Keyframes after the closure are fused into the re-integrated volume.

    Args:
        spec: Dataset spec with a GT mesh (a loop trajectory, e.g. ``synthetic:apartment``).
        voxel_m: Voxel size in metres.
        slam: ``SlamSimConfig``; None uses its defaults.
        samples: Points sampled per mesh by the evaluation.
        series_points: Extra evaluations of the drifted map before the closure (for the plot).
        depth_trunc_m: Depth beyond this is ignored.
        seed: Evaluation sampling seed.
        record: Append the record to ``results_dir`` (kind ``tsdf``).
        results_dir: Where records go.
        command: The command to record (default: this process's command line).

    Returns:
        One record: ``f1_gt_poses``, ``f1_drifted``, ``f1_after_update``, ``f1_reintegrated``,
        ``reintegrate_s`` (time to a consistent map), ``series`` and the timings.
    """
    from ngm_service.datasets.events import GraphUpdateEvent, KeyframeEvent
    from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam

    ds = _open(spec)
    cfg = TsdfConfig(voxel_m=float(voxel_m), depth_trunc_m=depth_trunc_m)
    slam = slam or SlamSimConfig()
    timeline = simulate_slam(ds, slam)
    updates = timeline.graph_updates
    if not updates:
        raise ValueError(f"{spec!r}: the simulated SLAM run has no loop closure")
    n_before = sum(1 for kid in timeline.keyframes.ids if kid <= max(updates[0].poses))
    marks = set(np.linspace(0, n_before, series_points + 2).astype(int)[1:-1].tolist())
    ev_kw = {"samples": samples, "seed": seed}
    K = ds.intrinsics
    loop = LoopClosureTsdf(cfg)
    gt: dict[int, np.ndarray] = {}
    frames: dict[int, Frame] = {}
    rec: dict[str, Any] = {
        "method": "tsdf",
        "mode": "loop",
        "scene": spec,
        "dataset": ds.name,
        "voxel_m": voxel_m,
        "device": "cpu",
        **_runtime(),
        "slam": asdict(slam),
        "series": [],
    }
    series = rec["series"]
    kf_ms: list[float] = []
    last_frame = 0
    for ev in timeline:
        if isinstance(ev, KeyframeEvent) and ev.frame is not None:
            kf_ms.append(1e3 * loop.add_keyframe(ev.keyframe_id, ev.frame))
            gt[ev.keyframe_id] = ev.T_W_C_gt if ev.T_W_C_gt is not None else ev.frame.T_W_C
            frames[ev.keyframe_id] = ev.frame
            last_frame = ev.keyframe_id
            if len(loop) in marks and "loop_frame" not in rec:
                m = _evaluate(loop.mesh(), ds.gt_mesh_path, np.array(list(gt.values())), K, **ev_kw)
                series.append({"frame": last_frame, "f1_5cm": m["f1_5cm"], "phase": "drifted"})
        elif isinstance(ev, GraphUpdateEvent) and "loop_frame" not in rec:
            traj = np.array(list(gt.values()))
            ghost = loop.mesh()
            m = _evaluate(ghost, ds.gt_mesh_path, traj, K, **ev_kw)
            rec |= {"loop_frame": last_frame, "n_keyframes_at_loop": len(loop)}
            rec |= {"f1_drifted": m["f1_5cm"], "f1_after_update": m["f1_5cm"]}
            rec["ghosted"] = {k: v for k, v in m.items() if k != "eval_s"}
            series.append({"frame": last_frame, "f1_5cm": m["f1_5cm"], "phase": "after_update"})
            loop.update_poses(ev.poses, ev.removed)
            fixed = loop.reintegrate()
            m = _evaluate(fixed, ds.gt_mesh_path, traj, K, **ev_kw)
            rec |= {"f1_reintegrated": m["f1_5cm"], "reintegrate_s": round(fixed.total_s, 3)}
            rec["reintegrated"] = {**fixed.timings(), **m}
            series.append({"frame": last_frame, "f1_5cm": m["f1_5cm"], "phase": "reintegrated"})
            ref = fuse([(f.rgb, f.depth_m, f.intrinsics, gt[k]) for k, f in frames.items()], cfg)
            rec["f1_gt_poses"] = _evaluate(ref, ds.gt_mesh_path, traj, K, **ev_kw)["f1_5cm"]
    if last_frame > rec.get("loop_frame", last_frame):
        m = _evaluate(loop.mesh(), ds.gt_mesh_path, np.array(list(gt.values())), K, **ev_kw)
        rec["f1_final"] = m["f1_5cm"]
        series.append({"frame": last_frame, "f1_5cm": m["f1_5cm"], "phase": "final"})
    rec |= {"n_keyframes": len(loop), "ms_per_frame": round(float(np.mean(kf_ms)), 3)}
    if command:
        rec["command"] = command
    if record:
        append_result("tsdf", rec, results_dir)
    return [rec]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ngm_service.bench.baselines.tsdf``: run, print, optionally record."""
    p = argparse.ArgumentParser(
        prog="python -m ngm_service.bench.baselines.tsdf",
        description="TSDF fusion baseline (Open3D ScalableTSDFVolume) with the paper's metrics.",
    )
    p.add_argument("--scene", required=True, help="dataset spec, e.g. synthetic:room")
    p.add_argument("--voxel", type=float, action="append", help="voxel size, m (repeatable)")
    p.add_argument("--keyframe-every", type=int, default=10, help="fuse every N-th frame")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--samples", type=int, default=200_000, help="eval samples per mesh")
    p.add_argument("--depth-trunc", type=float, default=5.0, help="max depth, m")
    p.add_argument("--loop", action="store_true", help="loop-closure scenario with drift")
    p.add_argument("--correction", choices=("gt", "pgo"), default="gt", help="loop correction")
    p.add_argument("--drift-trans", type=float, default=0.02, help="drift, m per m travelled")
    p.add_argument("--drift-yaw", type=float, default=0.5, help="drift, deg per m travelled")
    p.add_argument("--threads", type=int, default=None, help="OpenMP threads for Open3D")
    p.add_argument("--record", action="store_true", help="append to benchmarks/results")
    p.add_argument("--results-dir", type=Path, default=DEFAULT_RESULTS_DIR)
    p.add_argument("--json", action="store_true", help="print the records as JSON")
    a = p.parse_args(argv)
    cmd = current_command() if argv is None else shlex.join([*p.prog.split(), *argv])
    if a.threads is not None:  # read by OpenMP when Open3D is first imported (lazily, below)
        if "open3d" in sys.modules:
            raise SystemExit("--threads must be set before open3d is imported")
        os.environ["OMP_NUM_THREADS"] = str(a.threads)
    if a.loop:
        from ngm_service.datasets.slam_sim import SlamSimConfig

        slam = SlamSimConfig(
            keyframe_every=a.keyframe_every,
            correction=a.correction,
            drift_trans_m_per_m=a.drift_trans,
            drift_yaw_deg_per_m=a.drift_yaw,
        )
        recs = [
            rec
            for voxel in a.voxel or [0.02]
            for rec in run_tsdf_loop(
                a.scene,
                voxel,
                slam,
                a.samples,
                depth_trunc_m=a.depth_trunc,
                record=a.record,
                results_dir=a.results_dir,
                command=cmd,
            )
        ]
    else:
        recs = run_tsdf_quality(
            a.scene,
            a.voxel or (0.01, 0.02, 0.04),
            a.keyframe_every,
            a.samples,
            max_frames=a.max_frames,
            depth_trunc_m=a.depth_trunc,
            record=a.record,
            results_dir=a.results_dir,
            command=cmd,
        )
    if a.json:
        json.dump(recs, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        for r in recs:
            keys = (
                "voxel_m",
                "n_frames",
                "ms_per_frame",
                "f1_5cm",
                "f1_drifted",
                "f1_reintegrated",
                "reintegrate_s",
            )
            print("  ".join(f"{k}={r[k]}" for k in keys if k in r))
    return 0
