"""``ngm-service demo``: the whole product on one synthetic multi-room loop, in one process.

Steps: start the service (cpu profile, lockstep, embedded router on a free loopback port) ->
render a two-room loop -> simulate SLAM with odometry drift -> replay it through the real
client over Zenoh -> snapshot the mesh just before the loop-closure graph update -> send it ->
keep mapping to the end of the loop -> mesh again -> render a view -> replay the same keyframes
with ground-truth poses into a second map with the same training budget (the reference) ->
score every mesh against the ground-truth mesh -> report.json.

Why the closure comes before the end of the loop (``FULL.loop_frame``): fields move rigidly
with their keyframes when the graph changes, but a field that was trained from keyframes whose
relative pose was wrong (the start room seen again through drifted poses) keeps the doubled
surface it learnt. A real SLAM system closes the loop soon after it recognises the place, and
the keyframes that follow, at corrected poses, retrain those fields. docs/demo.md has the
measurements (closure at the very end: after / GT F1 0.86-0.96, depending on the drift).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ngm_service.config import NgmSettings


@dataclass(frozen=True)
class DemoPlan:
    """Size of the demo run: the scene, the simulated SLAM and the training budget."""

    spec: str
    """Dataset spec of the scene."""
    keyframe_every: int
    """A keyframe every this many frames."""
    iterations_per_keyframe: int | None
    """Lockstep training steps per keyframe (None: the profile's ``iterations_per_frame``)."""
    voxel_size_m: float
    """Mesh voxel size."""
    render_size: tuple[int, int]
    """Width, height of the rendered view."""
    eval_samples: int
    """Surface samples per mesh in the evaluation."""
    drift_trans_m_per_m: float = 0.02
    """Odometry translation drift (``SlamSimConfig``)."""
    drift_yaw_deg_per_m: float = 0.5
    """Odometry yaw drift (``SlamSimConfig``)."""
    loop_frame: int | None = None
    """Frame of the loop closure (None: the last frame of a whole-lap scene)."""
    drift_seed: int = 0
    """Seed of the drift random walks (``SlamSimConfig.seed``)."""
    training: dict[str, Any] = field(default_factory=dict)
    """Overrides of the profile's ``training`` settings."""
    tiny: bool = False
    """Shrink the training budget and skip torch.compile (test-size runs)."""


FULL = DemoPlan(
    "synthetic:apartment?rooms=2&frames=120&width=320&height=240",
    keyframe_every=6,
    iterations_per_keyframe=16,
    voxel_size_m=0.05,
    render_size=(160, 120),
    eval_samples=100_000,
    drift_trans_m_per_m=0.03,
    drift_yaw_deg_per_m=1.0,
    loop_frame=90,
    drift_seed=1,
    training={"fields_per_step": 32, "rays_per_field": 64, "learning_rate": 1e-2},
)
"""The README's demo."""
QUICK = DemoPlan(
    "synthetic:room?frames=28&width=64&height=48",
    keyframe_every=4,
    iterations_per_keyframe=None,
    voxel_size_m=0.25,
    render_size=(32, 24),
    eval_samples=20_000,
    tiny=True,
)
"""A seconds-long run for the tests."""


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


def timeline_for(plan: DemoPlan) -> tuple[Any, Any]:
    """The plan's dataset and its simulated SLAM timeline (drifted keyframes, one closure)."""
    from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam

    dataset = open_dataset(plan.spec)
    cfg = SlamSimConfig(
        keyframe_every=plan.keyframe_every,
        drift_trans_m_per_m=plan.drift_trans_m_per_m,
        drift_yaw_deg_per_m=plan.drift_yaw_deg_per_m,
        loop_frame=plan.loop_frame,
        seed=plan.drift_seed,
    )
    return dataset, simulate_slam(dataset, cfg)


def demo_settings(settings: NgmSettings, map_id: str, plan: DemoPlan) -> NgmSettings:
    """``settings`` with the plan's training budget, lockstep, no data dir, and an embedded
    router on a free loopback port serving ``map_id``."""
    update = _tiny(settings) if plan.tiny else {}
    training = dict(plan.training)
    if plan.iterations_per_keyframe is not None:
        training["iterations_per_frame"] = plan.iterations_per_keyframe
    if training:
        base = update.get("training", settings.training)
        update["training"] = type(base).model_validate({**base.model_dump(), **training})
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
    from ngm_client import NgmClient
    from ngm_frontends.replay import replay_timeline
    from ngm_service.app import start_service

    service = start_service(demo_settings(settings, map_id, plan), session=session)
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


def drift_at_closure(timeline: Any) -> dict[str, float]:
    """How far off the loop keyframe was when it was inserted (before its graph update).

    ``point_2m_error_m`` is the displacement of the point 2 m in front of its camera: the
    misplacement of what that keyframe saw, position and yaw error together.
    """
    import numpy as np

    if not timeline.graph_updates:
        return {}
    kfs = timeline.keyframes
    # The loop keyframe is the last one inserted before the first graph update.
    seq = [type(e).__name__ for e in timeline.iter_events(load_frames=False)]
    n_before = seq[: seq.index("GraphUpdateEvent")].count("KeyframeEvent")
    D, G = kfs.T_W_C_inserted[n_before - 1], kfs.T_W_C_gt[n_before - 1]
    p_C = np.array([0.0, 0.0, 2.0])
    err = (D[:3, :3] @ p_C + D[:3, 3]) - (G[:3, :3] @ p_C + G[:3, 3])
    cos = np.clip((np.trace(D[:3, :3].T @ G[:3, :3]) - 1) / 2, -1.0, 1.0)
    return {
        "loop_keyframe": int(kfs.ids[n_before - 1]),
        "position_error_m": float(np.linalg.norm(D[:3, 3] - G[:3, 3])),
        "rotation_error_deg": float(np.degrees(np.arccos(cos))),
        "point_2m_error_m": float(np.linalg.norm(err)),
    }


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
