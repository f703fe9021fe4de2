"""``ngm-bench slam``: the ``ngm-slam`` front-end on a scene, scored against ground truth.

A service is started (``ServiceProcess``), the front-end tracks the scene from its images
alone and streams keyframes, frame poses and graph updates through ``NgmClient``; after
``--settle-s`` of training the mesh is fetched. The trajectory is scored as SLAM papers do:
ATE RMSE after an SE(3) alignment without scale (``eval.trajectory``, as evo's APE) over every
tracked frame, before the loop closures (odometry alone) and after them. The mesh, moved by the
same alignment, is scored against the GT mesh (F1@5cm), beside the same keyframes mapped at
their ground-truth poses in a second service for the same settle time. Before the service
starts, the front-end runs once alone over the scene (nothing sent) for its own frame rate
(``frontend_fps_alone``; ``frontend_fps`` is the rate with the service beside it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.bench.quality import _Progress

MESH_VOXEL_M = 0.02


def add_slam_parser(sub: Any) -> None:
    """Register ``ngm-bench slam`` on the subcommand parsers."""
    p = sub.add_parser("slam", help="map a scene with the ngm-slam front-end; ATE and F1")
    p.add_argument("--scene", required=True, help="dataset spec")
    p.add_argument("--rate", type=float, default=None, help="camera rate, Hz (None: all)")
    p.add_argument("--profile", default="cpu")
    p.add_argument("--config", type=Path, default=None, help="extra service settings YAML")
    p.add_argument("--settle-s", type=float, default=10.0, help="training before the mesh")
    p.add_argument("--no-gt-run", action="store_true", help="skip the map at GT poses")
    p.add_argument(
        "--no-alone", action="store_true", help="skip the front-end's own pass without a service"
    )
    p.add_argument("--samples", type=int, default=200_000, help="points of the F1 metric")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the record as one JSON line")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--results-dir", type=Path, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=main)


def main(args: argparse.Namespace) -> int:
    """Run ``ngm-bench slam``: record, append (unless ``--no-record``) and print."""
    from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result, strict_json

    record = run_slam(args)
    if not args.no_record:
        path = append_result("slam", record, Path(args.results_dir or DEFAULT_RESULTS_DIR))
        record["results_file"] = str(path)
    if args.json:
        print(json.dumps(strict_json(record)))
    return 0


def run_slam(args: argparse.Namespace) -> dict[str, Any]:
    """The benchmark of the module docstring; returns the record."""
    from ngm_frontends.slam_tracking import TrackingConfig, set_process_openmp_threads

    # the front-end's OpenMP threads, set before anything loads OpenMP; the services it
    # starts get the variable as it was
    service_env = {"OMP_NUM_THREADS": set_process_openmp_threads(TrackingConfig().threads)}
    from ngm_frontends.slam import SlamConfig
    from ngm_frontends.slam_cli import run
    from ngm_service.datasets import open_dataset
    from ngm_service.eval.trajectory import ate
    from ngm_service.transport.service_process import ServiceProcess

    log = _Progress(args.quiet)
    ds = open_dataset(args.scene)
    alone = None if args.no_alone else _fps_alone(ds, log)
    with ServiceProcess(args.profile, args.config, log, prefix="ngm-slam-", env=service_env) as svc:
        ngm, _ready = svc.connect()
        try:
            log(f"{args.scene}: tracking {len(ds)} frames")
            stats, stopped = run(ngm, ds, SlamConfig(), args.rate, progress=not args.quiet)
            mesh = _settled_mesh(ngm, args.settle_s, log)
        finally:
            ngm.close()
    gt = ds.poses_W_C[np.asarray(stats.frame_ids, int)]
    after, before = ate(stats.trajectory_W_C(), gt), ate(stats.trajectory_W_C(True), gt)
    log(f"ATE {before.rmse_m * 100:.2f} cm before the closures, {after.rmse_m * 100:.2f} after")
    rec: dict[str, Any] = {
        "bench": "slam",
        "scene": args.scene,
        "rate": args.rate,
        "profile": args.profile,
        "ate_rmse_cm": 100 * after.rmse_m,
        "ate_rmse_cm_before_closure": 100 * before.rmse_m,
        "ate_max_cm": 100 * after.max_m,
        "ate_pct_path": after.pct_path,
        "path_m": after.path_m,
        "tracking_stopped": stopped,
        **stats.summary(),
        "frontend_fps_alone": alone,
    }
    frames = np.arange(len(ds))
    rec["f1_5cm"] = _f1(mesh, after.T_align, ds, frames, args)
    if not args.no_gt_run:
        kf_frames = [stats.keyframe_frame[k] for k in sorted(stats.keyframe_frame)]
        rec["f1_5cm_gt_poses"] = _f1(
            _gt_map(ds, kf_frames, args, log, service_env), np.eye(4), ds, frames, args
        )
    log(json.dumps({k: rec[k] for k in ("ate_rmse_cm", "f1_5cm", "frontend_fps")}))
    return rec


def _fps_alone(ds: Any, log: Any) -> float | None:
    """Front-end frames per second with no service on the machine (every frame, loop
    closing on, nothing sent): the issue's "front-end alone" figure; the record's
    ``frontend_fps`` is the same with the service beside it."""
    from ngm_frontends.slam import Frontend, SlamConfig, TrackingLost, paced

    log("the front-end alone, no service")
    front = Frontend(lambda *_: None, lambda *_: None, SlamConfig(), lambda *_: None)
    try:
        for frame in paced(ds, None, front.stats):
            front.process(frame)
    except TrackingLost:
        pass
    finally:
        front.finish()
    return front.stats.summary()["frontend_fps"]


def _settled_mesh(ngm: Any, settle_s: float, log: Any) -> Any:
    time.sleep(settle_s)
    t0 = time.perf_counter()
    mesh = ngm.mesh(voxel_size_m=MESH_VOXEL_M, format="arrays", timeout_s=600.0)
    log(f"mesh: {mesh.num_vertices} vertices in {time.perf_counter() - t0:.1f} s")
    return mesh


def _gt_map(
    ds: Any, frames: list[int], args: argparse.Namespace, log: Any, env: dict[str, str | None]
) -> Any:
    """The same keyframes at their ground-truth poses, mapped for the same settle time."""
    from ngm_service.transport.service_process import ServiceProcess

    with ServiceProcess(args.profile, args.config, log, prefix="ngm-slam-gt-", env=env) as svc:
        ngm, _ready = svc.connect()
        try:
            log(f"the {len(frames)} keyframes at ground-truth poses")
            for kid, i in enumerate(frames):
                f = ds[i]
                ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C,
                                 timestamp_s=float(f.timestamp_s))  # fmt: skip
            return _settled_mesh(ngm, args.settle_s, log)
        finally:
            ngm.close()


def _f1(mesh: Any, T_align: np.ndarray, ds: Any, frames: np.ndarray, args: Any) -> float | None:
    from ngm_service.bench.quality import evaluate_on_dataset

    v = np.asarray(mesh.vertices, np.float64) @ T_align[:3, :3].T + T_align[:3, 3]
    metrics = evaluate_on_dataset(v, mesh.faces, ds, frames, args.samples, args.seed)
    return metrics.get("f1_5cm")
