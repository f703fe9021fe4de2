"""``ngm-service demo``: the whole product on one synthetic multi-room loop, in one process.

Steps: start the service (cpu profile, lockstep, embedded router on a free loopback port) ->
render a two-room loop -> simulate SLAM with odometry drift -> replay it through the real
client over Zenoh -> snapshot the mesh just before the loop-closure graph update -> send it ->
keep mapping to the end of the loop -> mesh again -> render a view -> replay the same keyframes
with ground-truth poses into a second map with the same training budget (the reference) ->
score every mesh against the ground-truth mesh -> report.json.

The plan, its timeline and settings live in ``ngm_service.demo_plan`` (re-exported here);
``main`` is the command's entry (``ngm_service.cli``). This module uses ``ngm_service.app``,
never the other way round.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

from ngm_service.config import NgmSettings
from ngm_service.demo_plan import (
    FULL,
    QUICK,
    DemoPlan,
    demo_settings,
    drift_at_closure,
    timeline_for,
)
from ngm_service.process_setup import setup_logging, tune_allocator

__all__ = [  # the plan's names stay importable from here
    "FULL",
    "OUTPUT_FILES",
    "QUICK",
    "DemoPlan",
    "demo_settings",
    "drift_at_closure",
    "main",
    "run_demo",
    "timeline_for",
]


class _GroundTruthPoses:
    """The same timeline with every keyframe at its true pose and no graph updates."""

    def __init__(self, timeline: Any) -> None:
        self._timeline = timeline
        self._n = sum(
            1
            for e in timeline.iter_events(load_frames=False)
            if type(e).__name__ == "KeyframeEvent"
        )

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Any:
        for event in self._timeline:
            if type(event).__name__ == "KeyframeEvent" and event.T_W_C_gt is not None:
                event.frame.T_W_C = event.T_W_C_gt
                yield event


def _plan(args: argparse.Namespace) -> DemoPlan:
    plan = QUICK if args.quick else FULL
    if args.frames:
        base, _, query = plan.spec.partition("?")
        opts = dict(kv.split("=") for kv in query.split("&"))
        old_frames, opts["frames"] = int(opts["frames"]), str(args.frames)
        spec = base + "?" + "&".join(f"{k}={v}" for k, v in opts.items())
        loop = plan.loop_frame  # the same place on the loop
        if loop is not None:
            loop = min(args.frames - 1, round(loop * args.frames / old_frames))
        plan = dataclasses.replace(plan, spec=spec, loop_frame=loop)
    return plan


def _say(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _score(mesh_path: Path, dataset: Any, samples: int) -> dict[str, float]:
    from ngm_service.eval import evaluate_mesh

    metrics = evaluate_mesh(
        str(mesh_path),
        str(dataset.gt_mesh_path),
        trajectory_W_C=dataset.poses_W_C,
        intrinsics=dataset.intrinsics,
        samples=samples,
    )
    return {k: float(v) for k, v in metrics.items() if isinstance(v, int | float)}


def _run_map(
    settings: NgmSettings,
    session: Any,
    dataset: Any,
    timeline: Any,
    out: Path,
    plan: DemoPlan,
    map_id: str,
    *,
    snapshot: bool,
) -> dict[str, Any]:
    """Serve one map on ``session``, replay ``timeline`` into it, write its meshes (and with
    ``snapshot``, the mesh before the loop closure and the rendered view)."""
    from ngm_client import NgmClient, warming_note
    from ngm_frontends.replay import replay_timeline
    from ngm_service.app import start_service

    service = start_service(demo_settings(settings, map_id, plan), session=session)
    timings: dict[str, float] = {}
    try:
        ngm = NgmClient.connect(service.endpoint, map_id, timeout_s=600.0)
        ngm.wait_until_ready(60.0, on_warming=lambda st: _say(warming_note(st)))

        def before_closure(_event: Any) -> None:
            if snapshot:
                t0 = time.perf_counter()
                ngm.mesh(plan.voxel_size_m).save(out / "mesh_before_closure.ply")
                timings["mesh_before_s"] = time.perf_counter() - t0
                _say("loop closure: mesh before written; sending the graph update")

        t0 = time.perf_counter()
        stats = replay_timeline(ngm, timeline, before_graph_update=before_closure)
        timings["replay_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        name = "mesh_after_closure.ply" if snapshot else "mesh_gt_poses.ply"
        ngm.mesh(plan.voxel_size_m).save(out / name)
        timings["mesh_s"] = time.perf_counter() - t0
        status = ngm.status().model_dump(mode="json")
        view = _render(ngm, dataset, timeline, plan, out) if snapshot else None
        ngm.close()
    finally:
        service.close()
    return {"stats": stats.summary(), "timings": timings, "status": status, "view": view}


def _render(ngm: Any, dataset: Any, timeline: Any, plan: DemoPlan, out: Path) -> str:
    """``render_view.png``: camera image | map colour | map depth, at the loop keyframe's true
    pose (the place the closure repaired; the first keyframe without a closure)."""
    import numpy as np
    from PIL import Image

    keyframes = [
        e for e in timeline.iter_events(load_frames=False) if type(e).__name__ == "KeyframeEvent"
    ]
    loop_id = drift_at_closure(timeline).get("loop_keyframe", keyframes[0].keyframe_id)
    kf = next(e for e in keyframes if e.keyframe_id == loop_id)
    frame = dataset[kf.keyframe_id]  # keyframe ids are frame indices
    w, h = plan.render_size
    view = ngm.render(kf.T_W_C_gt, frame.intrinsics, w, h)
    depth = view.depth_m if view.depth_m is not None else np.zeros((h, w), np.float32)
    d = np.clip(depth / max(1e-6, float(depth.max())), 0, 1)
    depth_rgb = (np.stack([d, d, d], -1) * 255).astype(np.uint8)
    rgb = view.rgb if view.rgb is not None else depth_rgb
    camera = np.asarray(Image.fromarray(frame.rgb).resize((w, h), Image.BILINEAR))
    path = out / "render_view.png"
    Image.fromarray(np.concatenate([camera, rgb, depth_rgb], axis=1)).save(path)
    return path.name


OUTPUT_FILES = (
    "mesh_before_closure.ply",
    "mesh_after_closure.ply",
    "mesh_gt_poses.ply",
    "render_view.png",
    "report.json",
)
"""What the demo writes into ``--out`` (stale copies are removed first)."""


def main(args: argparse.Namespace, settings: NgmSettings) -> int:
    """Entry of ``ngm-service demo``: quiet logging, the allocator tuned, then the demo."""
    setup_logging("WARNING")
    tune_allocator()
    return run_demo(args, settings)


def run_demo(args: argparse.Namespace, settings: NgmSettings) -> int:
    """Run the demo; returns the process exit code."""
    import zenoh

    from ngm_service.transport.session import hermetic_config

    t_start = time.perf_counter()
    plan = _plan(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUT_FILES:  # a failed run must not leave an older run's files behind
        (out / name).unlink(missing_ok=True)
    _say(f"scene {plan.spec}; output in {out.resolve()}")
    dataset, timeline = timeline_for(plan)
    drift = drift_at_closure(timeline)
    router = zenoh.open(hermetic_config("router", listen=["tcp/127.0.0.1:0"], adminspace=True))
    try:
        _say(
            f"run 1/2: drifted SLAM poses ({len(timeline.keyframes.ids)} keyframes, "
            f"{drift.get('point_2m_error_m', 0.0) * 100:.0f} cm of drift at the loop closure)"
        )
        slam = _run_map(settings, router, dataset, timeline, out, plan, "demo", snapshot=True)
        _say("run 2/2: the same keyframes at ground-truth poses (the reference)")
        reference = _run_map(
            settings, router, dataset, _GroundTruthPoses(timeline), out, plan, "gt", snapshot=False
        )
    finally:
        router.close()
    _say("scoring the meshes against the ground truth")
    report = _report(plan, dataset, out, slam, reference)
    report["drift"] = drift
    report["total_s"] = time.perf_counter() - t_start
    (out / "report.json").write_text(json.dumps(report, indent=2))
    _say(
        f"F1@5cm before closure {report['f1_before_closure']:.3f}, after "
        f"{report['f1_after_closure']:.3f}, ground-truth poses {report['f1_gt_poses']:.3f} "
        f"(after / GT = {report['ratio_after_vs_gt']:.3f}); {report['total_s']:.0f} s"
    )
    _say(f"files in {out.resolve()}: {', '.join(report['files'])}")
    return 0


def _report(
    plan: DemoPlan, dataset: Any, out: Path, slam: dict[str, Any], reference: dict[str, Any]
) -> dict[str, Any]:
    t0 = time.perf_counter()
    before_path = out / "mesh_before_closure.ply"
    before = _score(before_path, dataset, plan.eval_samples) if before_path.exists() else {}
    after = _score(out / "mesh_after_closure.ply", dataset, plan.eval_samples)
    gt = _score(out / "mesh_gt_poses.ply", dataset, plan.eval_samples)
    f1 = "f1_5cm"
    ratio = after.get(f1, 0.0) / max(1e-9, gt.get(f1, 0.0))
    return {
        "scene": plan.spec,
        "f1_before_closure": before.get(f1, float("nan")),
        "f1_after_closure": after.get(f1, float("nan")),
        "f1_gt_poses": gt.get(f1, float("nan")),
        "after_over_gt": ratio,
        "ratio_after_vs_gt": ratio,
        "consistent_after_closure": ratio >= 0.95,
        "metrics": {"before_closure": before, "after_closure": after, "gt_poses": gt},
        "plan": _plan_summary(plan),
        "slam_run": slam,
        "gt_pose_run": reference,
        "eval_s": time.perf_counter() - t0,
        "files": [name for name in OUTPUT_FILES if name == "report.json" or (out / name).exists()],
    }


def _plan_summary(plan: DemoPlan) -> dict[str, Any]:
    summary = dataclasses.asdict(plan)
    summary["render_size"] = list(plan.render_size)
    return summary
