"""``ngm-service demo``: the whole product on one synthetic multi-room loop, in one process.

Steps: start the service (cpu profile, lockstep, embedded router on a free loopback port) ->
render a synthetic apartment loop -> simulate SLAM with odometry drift -> replay it through the
real client over Zenoh -> snapshot the mesh just before the loop-closure graph update -> send
it -> mesh again -> render a view -> replay the same keyframes with ground-truth poses into a
second map (the reference) -> score every mesh against the ground-truth mesh -> report.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ngm_service.config import NgmSettings


@dataclass(frozen=True)
class DemoPlan:
    """Size of the demo run."""

    spec: str
    keyframe_every: int
    voxel_size_m: float
    render_size: tuple[int, int]
    eval_samples: int
    tiny: bool = False
    """Shrink the training budget and skip torch.compile (test-size runs)."""


FULL = DemoPlan("synthetic:apartment?frames=200&width=320&height=240", 8, 0.1, (64, 48), 100_000)
QUICK = DemoPlan(
    "synthetic:room?frames=28&width=64&height=48", 4, 0.25, (32, 24), 20_000, tiny=True
)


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
        opts["frames"] = str(args.frames)
        plan = DemoPlan(
            base + "?" + "&".join(f"{k}={v}" for k, v in opts.items()),
            plan.keyframe_every,
            plan.voxel_size_m,
            plan.render_size,
            plan.eval_samples,
            plan.tiny,
        )
    return plan


def _demo_settings(settings: NgmSettings, map_id: str, plan: DemoPlan) -> NgmSettings:
    update = _tiny(settings) if plan.tiny else {}
    transport = settings.transport.model_copy(
        update={"mode": "router", "listen": ["tcp/127.0.0.1:0"], "connect": [], "map_id": map_id}
    )
    engine = settings.engine.model_copy(update={"mode": "lockstep"})
    storage = settings.storage.model_copy(update={"data_dir": None})
    update.update(transport=transport, engine=engine, storage=storage)
    return settings.model_copy(update=update)


def _tiny(settings: NgmSettings) -> dict[str, Any]:
    training = settings.training.model_copy(
        update={"fields_per_step": 2, "rays_per_field": 64, "iterations_per_frame": 2}
    )
    encoding = settings.map.encoding.model_copy(update={"compile": "off", "kind": "hashgrid"})
    return {"training": training, "map": settings.map.model_copy(update={"encoding": encoding})}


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
    timeline: Any,
    out: Path,
    plan: DemoPlan,
    map_id: str,
    *,
    snapshot: bool,
) -> dict[str, Any]:
    """Serve one map on ``session``, replay ``timeline`` into it, write its meshes."""
    from ngm_client import NgmClient
    from ngm_frontends.replay import replay_timeline
    from ngm_service.app import start_service

    service = start_service(_demo_settings(settings, map_id, plan), session=session)
    timings: dict[str, float] = {}
    try:
        ngm = NgmClient.connect(service.endpoint, map_id, timeout_s=600.0)
        ngm.wait_until_ready(60.0)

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
        view = _render(ngm, timeline, plan, out) if snapshot else None
        ngm.close()
    finally:
        service.close()
    return {"stats": stats.summary(), "timings": timings, "status": status, "view": view}


def _render(ngm: Any, timeline: Any, plan: DemoPlan, out: Path) -> str:
    import numpy as np
    from PIL import Image

    kf = next(
        e for e in timeline.iter_events(load_frames=True) if type(e).__name__ == "KeyframeEvent"
    )
    w, h = plan.render_size
    view = ngm.render(kf.T_W_C_gt, kf.frame.intrinsics, w, h)
    depth = view.depth_m if view.depth_m is not None else np.zeros((h, w), np.float32)
    d = np.clip(depth / max(1e-6, float(depth.max())), 0, 1)
    depth_rgb = (np.stack([d, d, d], -1) * 255).astype(np.uint8)
    rgb = view.rgb if view.rgb is not None else depth_rgb
    path = out / "render_view.png"
    Image.fromarray(np.concatenate([rgb, depth_rgb], axis=1)).save(path)
    return path.name


def run_demo(args: argparse.Namespace, settings: NgmSettings) -> int:
    """Run the demo; returns the process exit code."""
    import zenoh

    from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam
    from ngm_service.transport.session import hermetic_config

    t_start = time.perf_counter()
    plan = _plan(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _say(f"scene {plan.spec}; output in {out.resolve()}")
    dataset = open_dataset(plan.spec)
    timeline = simulate_slam(dataset, SlamSimConfig(keyframe_every=plan.keyframe_every))
    router = zenoh.open(hermetic_config("router", listen=["tcp/127.0.0.1:0"], adminspace=True))
    try:
        _say("run 1/2: drifted SLAM poses, loop closure at the end")
        slam = _run_map(settings, router, timeline, out, plan, "demo", snapshot=True)
        _say("run 2/2: the same keyframes at ground-truth poses (reference)")
        reference = _run_map(
            settings, router, _GroundTruthPoses(timeline), out, plan, "gt", snapshot=False
        )
    finally:
        router.close()
    _say("scoring meshes against the ground truth")
    report = _report(plan, dataset, out, slam, reference, time.perf_counter() - t_start)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    _say(
        f"F1@5cm before {report['f1_before_closure']:.3f}, after "
        f"{report['f1_after_closure']:.3f}, GT-pose run {report['f1_gt_poses']:.3f} "
        f"(after / GT = {report['after_over_gt']:.3f}); {report['total_s']:.0f} s"
    )
    _say(f"files: {', '.join(report['files'])} in {out.resolve()}")
    return 0


def _report(
    plan: DemoPlan,
    dataset: Any,
    out: Path,
    slam: dict[str, Any],
    reference: dict[str, Any],
    total_s: float,
) -> dict[str, Any]:
    before = (
        _score(out / "mesh_before_closure.ply", dataset, plan.eval_samples)
        if (out / "mesh_before_closure.ply").exists()
        else {}
    )
    after = _score(out / "mesh_after_closure.ply", dataset, plan.eval_samples)
    gt = _score(out / "mesh_gt_poses.ply", dataset, plan.eval_samples)
    f1 = "f1_5cm"
    files = sorted(p.name for p in out.iterdir() if p.suffix in {".ply", ".png"})
    return {
        "scene": plan.spec,
        "f1_before_closure": before.get(f1, float("nan")),
        "f1_after_closure": after.get(f1, float("nan")),
        "f1_gt_poses": gt.get(f1, float("nan")),
        "after_over_gt": after.get(f1, 0.0) / max(1e-9, gt.get(f1, 0.0)),
        "metrics": {"before_closure": before, "after_closure": after, "gt_poses": gt},
        "slam_run": slam,
        "gt_pose_run": reference,
        "total_s": total_s,
        "files": [*files, "report.json"],
    }
