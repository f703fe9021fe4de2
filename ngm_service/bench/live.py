"""``ngm-bench live``: the map a user gets, streamed through a running service at the sensor rate.

One scene goes through the product as a user runs it: a real ``ngm-service serve`` subprocess
(continuous mode, its own Zenoh router on a free loopback port, ``--profile``/``--config``
passed through) and the replay front-end (``ngm_frontends.replay.replay_timeline``) pacing the
frames at ``--rate``. The keyframe images are rendered or decoded into memory first (while the
service starts), so the stream costs no more CPU than a camera driver would.

Poses: ``gt`` replays the SLAM simulator with zero drift and no loop closure; ``drift-closed``
its default odometry drift and one loop-closure graph update at the last frame (corrected to
the ground truth). The mesh is fetched over Zenoh (``NgmClient.mesh``, 2 cm) right when the
stream ends (``end_*``) and again after ``--settle-s`` seconds more of training (``settled_*``);
both are scored with the paper protocol against the GT mesh, culled by the GT poses of the
frames streamed. The service is stopped before anything is evaluated, and the TSDF baseline
(:mod:`.live_tsdf`) runs after it on the same keyframes. The record (``kind`` ``live``) is
appended to ``benchmarks/results/<date>-live.json``; fields are listed in docs/baselines.md.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.bench.baselines.results import strict_json
from ngm_service.bench.live_scenario import LiveScenario, prepare_scenario
from ngm_service.bench.live_tsdf import METRIC_KEYS
from ngm_service.bench.quality import _Progress
from ngm_service.datasets.slam_sim import FRONTEND_KEYFRAME_ROT_DEG, FRONTEND_KEYFRAME_TRANS_M

MESH_VOXEL_M = 0.02
MESH_TIMEOUT_S = 600.0


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``ngm-bench live`` (shared with ``ngm-bench suite``'s runs)."""
    p.add_argument("--scene", required=True, help="dataset spec with a GT mesh")
    p.add_argument("--rate", type=float, default=30.0, help="sensor frame rate, Hz")
    p.add_argument("--poses", choices=("gt", "drift-closed"), default="gt")
    p.add_argument("--settle-s", type=float, default=10.0, help="training after the stream, s")
    p.add_argument("--profile", default="cpu", help="settings profile of the service")
    p.add_argument("--config", type=Path, default=None, help="extra settings YAML (service)")
    p.add_argument("--keyframe-every", type=int, default=10, help="a keyframe every N frames")
    p.add_argument(
        "--keyframe-trans",
        type=_threshold,
        default=FRONTEND_KEYFRAME_TRANS_M,
        help="also a keyframe once the camera moved this far, m (0: off)",
    )
    p.add_argument(
        "--keyframe-rot",
        type=_threshold,
        default=FRONTEND_KEYFRAME_ROT_DEG,
        help="also a keyframe once the camera turned this much, degrees (0: off)",
    )
    p.add_argument("--seed", type=int, default=0, help="SLAM drift seed and evaluation seed")
    p.add_argument("--samples", type=int, default=200_000, help="surface samples per mesh")
    p.add_argument("--tsdf-voxel", type=float, default=0.02, help="TSDF baseline voxel, m")
    p.add_argument("--json", action="store_true", help="print the record as one JSON object")
    p.add_argument("--results-dir", type=Path, default=None, help="default benchmarks/results")
    p.add_argument("--no-record", action="store_true", help="do not append to the results file")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _threshold(text: str) -> float | None:
    """A keyframe threshold; 0 turns it off (None)."""
    value = float(text)
    return value if value > 0 else None


def add_live_parser(sub: Any) -> None:
    """Register ``ngm-bench live`` on the subcommand parsers."""
    p = sub.add_parser("live", help="stream a scene through a running service at sensor rate")
    add_live_arguments(p)
    p.set_defaults(run=main)


def live_namespace(scene: str, **options: Any) -> argparse.Namespace:
    """Arguments of one ``live`` run: the defaults, then ``options`` (for scripts and suite)."""
    p = argparse.ArgumentParser()
    add_live_arguments(p)
    args = p.parse_args(["--scene", scene])
    for key, value in options.items():
        if not hasattr(args, key):
            raise TypeError(f"unknown live option {key!r}")
        setattr(args, key, value)
    return args


def main(args: argparse.Namespace) -> int:
    """Run ``ngm-bench live``: record, append (unless ``--no-record``) and print."""
    record = run_live(args)
    if not args.no_record:
        record_result(record, args.results_dir)
    if args.json:
        print(json.dumps(strict_json(record)))
    else:
        print(summary_line(record))
    return 0


def record_result(record: dict[str, Any], results_dir: Path | None) -> None:
    """Append ``record`` to ``<results_dir>/<date>-live.json`` and note the file in it."""
    from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

    path = append_result("live", record, Path(results_dir or DEFAULT_RESULTS_DIR))
    record["results_file"] = str(path)


def summary_line(r: dict[str, Any]) -> str:
    """One human line of a record."""
    t = r["tsdf"]
    return (
        f"{r['scene']} ({r['poses']}): F1 end={r['end_f1_5cm']:.3f} "
        f"settled={r['settled_f1_5cm']:.3f} | mesh {r['end_mesh_s']:.1f} s | "
        f"it {r['end_iterations']}->{r['settled_iterations']} | steps/field median "
        f"{r['settled_field_steps_median']:.0f} | {r['map_mib_per_m2']:.2f} MiB/m2 | "
        f"TSDF F1={t['f1_5cm']:.3f}"
    )


def status_line(st: Any) -> str:
    """The service status as one log line."""
    return (
        f"keyframes={st.keyframes} fields={st.fields} it={st.iterations} "
        f"it/s={st.iterations_per_s:.1f} steps/field min={st.field_steps_min} "
        f"median={st.field_steps_median:.0f} bank={st.memory.get('field_bank', 0.0):.1f} MiB "
        f"queue={sum(st.queue_depth.values())}"
    )


def _status_fields(st: Any, prefix: str) -> dict[str, Any]:
    return {
        f"{prefix}iterations": st.iterations,
        f"{prefix}fields": st.fields,
        f"{prefix}field_steps_min": st.field_steps_min,
        f"{prefix}field_steps_median": st.field_steps_median,
        f"{prefix}iterations_per_s": st.iterations_per_s,
    }


def mesh_breakdown(timings: dict[str, float], round_trip_s: float) -> dict[str, float]:
    """Where a mesh request's round trip went: the service's stages (``MeshReply.timings``)
    and ``transfer_s``, the rest (reply encoding, Zenoh, decoding in the client)."""
    out = {k: round(float(v), 4) for k, v in timings.items()}
    out["transfer_s"] = round(max(0.0, round_trip_s - sum(timings.values())), 4)
    return out


def _timed_mesh(ngm: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    mesh = ngm.mesh(voxel_size_m=MESH_VOXEL_M, format="arrays", timeout_s=MESH_TIMEOUT_S)
    return mesh, time.perf_counter() - t0


def _parts(mesh: Any, round_trip_s: float) -> str:
    parts = mesh_breakdown(mesh.timings, round_trip_s)
    return ", ".join(f"{k[:-2]} {v:.2f}" for k, v in parts.items() if v >= 0.005)


def stream_through_service(sc: LiveScenario, ngm: Any, args: argparse.Namespace, log: Any) -> dict:
    """Stream, mesh at the end, train ``settle_s`` more, mesh again; returns the raw results."""
    from ngm_frontends.replay import replay_timeline

    log(f"streaming {sc.n_frames} frames ({len(sc.keyframes)} keyframes) at {args.rate:g} Hz")
    stats = replay_timeline(ngm, sc.events, rate_hz=args.rate or None, progress=not args.quiet)
    st_end = ngm.status()
    log(f"stream done in {stats.wall_s:.1f} s: {status_line(st_end)}")
    mesh_end, end_s = _timed_mesh(ngm)
    log(f"end mesh: {mesh_end.num_vertices} vertices in {end_s:.1f} s ({_parts(mesh_end, end_s)})")
    log(f"settling {args.settle_s:g} s")
    time.sleep(max(0.0, args.settle_s))
    st_settled = ngm.status()
    log(f"settled: {status_line(st_settled)}")
    mesh_settled, settled_s = _timed_mesh(ngm)
    log(
        f"settled mesh: {mesh_settled.num_vertices} vertices in {settled_s:.1f} s "
        f"({_parts(mesh_settled, settled_s)})"
    )
    region = region_after_one_keyframe(sc, ngm, mesh_settled.map_version)
    log(
        f"one keyframe more, then the changed region: {region['region_blocks']} blocks, "
        f"{region['region_faces']} faces in {region['region_mesh_s']:.2f} s"
    )
    return {
        "stats": stats,
        "status_end": st_end,
        "status_settled": st_settled,
        "meshes": {"end_": (mesh_end, end_s), "settled_": (mesh_settled, settled_s)},
        "region": region,
    }


def region_after_one_keyframe(sc: LiveScenario, ngm: Any, since_version: int) -> dict[str, Any]:
    """A viewer's refresh: one keyframe more (a frame between the stream's two middle
    keyframes, at its ground-truth pose: new rays, so the priors it meets change) while training
    goes on, then, on its map event, the mesh of what changed since ``since_version`` (the
    settled mesh's); its round trip, size and breakdown."""
    ids = sorted(k.keyframe_id for k in sc.keyframes)
    mid = ids[len(ids) // 2]
    before = ids[max(len(ids) // 2 - 1, 0)]
    f = sc.dataset[(before + mid) // 2]  # a keyframe again only when they are adjacent
    new_id = ids[-1] + 1
    T_W_C = f.T_W_C
    fused = threading.Event()  # a viewer refreshes on the map event, not on the ack (stored)
    sub = ngm.subscribe_events(lambda ev: ev.kind == "keyframe" and fused.set())
    try:
        ngm.add_keyframe(new_id, f.rgb, f.depth_m, f.intrinsics, T_W_C)
        if not fused.wait(MESH_TIMEOUT_S):
            raise RuntimeError(f"keyframe {new_id} was stored but no map event came")
    finally:
        sub.undeclare()
    t0 = time.perf_counter()
    mesh = ngm.mesh(
        MESH_VOXEL_M, format="arrays", since_version=since_version, timeout_s=MESH_TIMEOUT_S
    )
    round_trip = time.perf_counter() - t0
    return {
        "region_mesh_s": round_trip,
        "region_blocks": None if mesh.region_blocks is None else len(mesh.region_blocks),
        "region_faces": mesh.num_faces,
        "region_mesh_timings": mesh_breakdown(mesh.timings, round_trip),
    }


def run_live(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark described by ``live`` arguments; returns the record (not appended)."""
    from ngm_service.bench.live_tsdf import run_tsdf_live
    from ngm_service.transport.service_process import ServiceProcess

    log = _Progress(args.quiet)
    t_start = time.perf_counter()
    with ServiceProcess(args.profile, args.config, log) as svc:
        sc = prepare_scenario(
            args.scene, args.poses, args.keyframe_every, args.seed,
            args.keyframe_trans, args.keyframe_rot,
        )  # fmt: skip
        log(f"{args.scene}: {len(sc.keyframes)} keyframe images loaded in {sc.load_s:.1f} s")
        t_ready = time.perf_counter()
        ngm, ready = svc.connect()
        try:
            log(f"service ready ({ready.device}, profile {ready.profile})")
            ready_s = time.perf_counter() - t_ready
            run = stream_through_service(sc, ngm, args, log)
        finally:
            ngm.close()
    log("service stopped; evaluating")
    t_eval = time.perf_counter()
    evaluate = _evaluator(sc, args.samples, args.seed)
    record = _record(args, sc, run, ready, evaluate)
    record["service_ready_s"] = ready_s
    record["service_exit_code"] = svc.exit_code
    record["eval_s"] = time.perf_counter() - t_eval
    log(f"TSDF {args.tsdf_voxel * 100:g} cm at {args.rate:g} Hz")
    record["tsdf"] = run_tsdf_live(
        sc.keyframes, sc.final_poses, evaluate, args.rate, voxel_m=args.tsdf_voxel
    )
    record["wall_s"] = time.perf_counter() - t_start
    log(summary_line(record))
    return record


def _evaluator(sc: LiveScenario, samples: int, seed: int) -> Any:
    from ngm_service.bench.quality import evaluate_on_dataset

    frames_used = np.arange(sc.n_frames)

    def evaluate(vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
        return evaluate_on_dataset(vertices, faces, sc.dataset, frames_used, samples, seed)

    return evaluate


def _gt_area_m2(path: Path) -> float:
    import trimesh

    return float(trimesh.load(path, process=False, force="mesh").area)


def _record(args: Any, sc: LiveScenario, run: dict, ready: Any, evaluate: Any) -> dict[str, Any]:
    st_end, st_set = run["status_end"], run["status_settled"]
    bank_mb = float(st_set.memory.get("field_bank", 0.0))
    area = _gt_area_m2(sc.dataset.gt_mesh_path)
    ack = run["stats"].summary()
    rec: dict[str, Any] = {
        "bench": "live",
        "method": "ours",
        "scene": args.scene,
        "poses": args.poses,
        "rate": args.rate,
        "profile": args.profile,
        "config": None if args.config is None else str(args.config),
        "device": ready.device,
        "service_version": ready.service_version,
        "frames": sc.n_frames,
        "keyframes": len(sc.keyframes),
        "keyframe_every": args.keyframe_every,
        "keyframe_trans_m": args.keyframe_trans,
        "keyframe_rot_deg": args.keyframe_rot,
        "seed": args.seed,
        "settle_s": args.settle_s,
        "samples": args.samples,
        "voxel_size_m": MESH_VOXEL_M,
        "load_s": sc.load_s,
        "stream_s": run["stats"].wall_s,
        "stream_target_s": sc.n_frames / args.rate if args.rate else None,
        "graph_updates": ack["graph_updates"],
        "ack_ms_p50": ack["ack_ms_p50"],
        "ack_ms_p99": ack["ack_ms_p99"],
    }
    for prefix, (mesh, round_trip_s) in run["meshes"].items():
        metrics = evaluate(mesh.vertices, mesh.faces)
        rec.update({f"{prefix}{k}": metrics.get(k) for k in METRIC_KEYS})
        rec[f"{prefix}mesh_s"] = round_trip_s
        rec[f"{prefix}mesh_extract_s"] = mesh.extract_s
        rec[f"{prefix}mesh_timings"] = mesh_breakdown(mesh.timings, round_trip_s)
        rec[f"{prefix}vertices"] = mesh.num_vertices
    rec.update(run["region"])
    rec.update(_status_fields(st_end, "end_"))
    rec.update(_status_fields(st_set, "settled_"))
    rec["fields"] = st_set.fields
    rec["field_bank_mb"] = bank_mb
    rec["gt_area_m2"] = area
    rec["map_mib_per_m2"] = bank_mb / area if area > 0 else None
    return rec
