"""``ngm-bench quality``: the method alone, in lockstep, on a dataset; mesh + paper evaluation.

Lockstep: a keyframe every ``--keyframe-every`` frames, then exactly
``--iterations-per-keyframe`` training steps (defaults: the tuned pair of the profile in
``TUNED_LOCKSTEP``, else a keyframe every 10 frames with the profile's iterations per frame times
the stride, i.e. the paper's N_it per frame). ``--poses drift-closed`` replays the SLAM
simulator's drifted keyframe poses and its loop-closure graph update instead of the ground truth.
The mesh is evaluated in the ground-truth frame with culling by the GT trajectory of the frames
that were used.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_KEYFRAME_EVERY = 10
TUNED_LOCKSTEP = {"cpu": (10, 8)}
"""(keyframe stride, steps per keyframe) chosen by measurement per profile (docs/profiles.md)."""


class _Progress:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def dataset_keyframe(
    frame: Any, keyframe_id: int, T_W_C: np.ndarray, timestamp_s: float | None = None
) -> Any:
    """A mapper ``Keyframe`` from a dataset frame at pose ``T_W_C`` (default: the frame's
    timestamp)."""
    from ngm_service.core.types import Intrinsics, Keyframe

    k = frame.intrinsics
    return Keyframe(
        keyframe_id=int(keyframe_id),
        timestamp_s=float(frame.timestamp_s if timestamp_s is None else timestamp_s),
        rgb=np.asarray(frame.rgb, np.uint8),
        depth_m=np.asarray(frame.depth_m, np.float32),
        intrinsics=Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height),
        T_W_C=np.asarray(T_W_C, np.float64),
    )


class _Run:
    """State of one benchmark run (mapper, counters, timers)."""

    def __init__(self, mapper: Any, iterations: int, deadline_s: float | None, log: _Progress):
        self.mapper, self.iterations, self.deadline_s, self.log = (
            mapper,
            iterations,
            deadline_s,
            log,
        )
        self.train_s = 0.0
        self.points = 0
        self.keyframes = 0
        self.last_frame = -1
        self.truncated = False
        self.graph: dict[str, Any] = {}
        self.t0 = time.perf_counter()

    def out_of_time(self) -> bool:
        if self.deadline_s is not None and time.perf_counter() - self.t0 > self.deadline_s:
            self.truncated = True
        return self.truncated

    def train(self, steps: int) -> dict[str, float]:
        t = time.perf_counter()
        losses: dict[str, float] = {}
        for _ in range(steps):
            rep = self.mapper.train_step()
            self.points += rep.points
            losses = rep.losses or losses
        self.train_s += time.perf_counter() - t
        return losses

    def ingest(self, kf: Any, frame_index: int, total: int) -> None:
        self.mapper.add_keyframe(kf)
        self.keyframes += 1
        self.last_frame = frame_index
        losses = self.train(self.iterations)
        st = self.mapper.status()
        if self.keyframes % 5 == 1 or frame_index >= total - 1:
            self.log(
                f"frame {frame_index + 1}/{total} keyframes={st.keyframes} "
                f"fields={st.fields} it={st.iterations} loss={losses.get('total', 0):.4f}"
            )

    def graph_update(self, seq: int, poses: dict, removed: list) -> None:
        from ngm_service.core.types import GraphUpdate

        res = self.mapper.apply_graph_update(GraphUpdate(seq, poses, tuple(removed)))
        # as the engine's worker does before training goes on and before the next mesh: fuse
        # the priors the update left stale again (a bench that skips it measures a map no
        # user gets)
        t0, refused = time.perf_counter(), 0
        while n := self.mapper.maintain_prior(8):
            refused += n
        self.graph = {
            "graph_update_ms": res.apply_s * 1e3,
            "fields_moved": len(res.fields_moved),
            "graph_keyframes": len(poses),
            "prior_refused_fields": refused,
            "prior_refuse_s": time.perf_counter() - t0,
        }
        self.log(
            f"graph update seq={seq}: {len(res.fields_moved)} fields moved in "
            f"{res.apply_s * 1e3:.1f} ms"
        )


def _run_gt(run: _Run, ds: Any, frames: np.ndarray, every: int) -> None:
    for i in frames[::every]:
        if run.out_of_time():
            break
        frame = ds[int(i)]
        run.ingest(dataset_keyframe(frame, int(i), frame.T_W_C), int(i), int(frames[-1]) + 1)


def _run_drift(run: _Run, ds: Any, n_frames: int, every: int, seed: int) -> None:
    from ngm_service.datasets.events import GraphUpdateEvent, KeyframeEvent
    from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam

    loop = n_frames - 1 if n_frames < len(ds) else None
    n_keyframes = -(-n_frames // every)
    gap = max(1, min(SlamSimConfig.min_loop_gap, n_keyframes // 2))
    cfg = SlamSimConfig(keyframe_every=every, seed=seed, loop_frame=loop, min_loop_gap=gap)
    timeline = simulate_slam(ds, cfg)
    for ev in timeline.iter_events(load_frames=True):
        if isinstance(ev, KeyframeEvent):
            if ev.keyframe_id >= n_frames or run.out_of_time():
                break
            run.ingest(
                dataset_keyframe(ev.frame, ev.keyframe_id, ev.frame.T_W_C), ev.keyframe_id, n_frames
            )
        elif isinstance(ev, GraphUpdateEvent):
            run.graph_update(ev.seq, ev.poses, list(ev.removed))


def _model_mb(bank: Any) -> float:
    """Parameters of the live fields (no optimizer moments), MiB."""
    per_field = sum(v[0].numel() * v.element_size() for v in bank.params.values())
    return float(int(bank.alive.sum()) * per_field / 2**20)


def evaluate_on_dataset(
    vertices_W: np.ndarray,
    faces: np.ndarray,
    ds: Any,
    frames_used: np.ndarray | None = None,
    samples: int = 200_000,
    seed: int = 0,
) -> dict:
    """The paper's metrics of a world-frame mesh against the dataset's GT mesh, culled by the
    GT poses of ``frames_used`` (None: every frame); an empty mesh scores F1 0."""
    import trimesh

    from ngm_service.eval import evaluate_mesh

    if len(faces) == 0:
        return {
            "f1_5cm": 0.0,
            "acc_ratio_5cm": 0.0,
            "comp_ratio_5cm": 0.0,
            "acc_cm": float("nan"),
            "comp_cm": float("inf"),
        }
    poses = np.asarray(ds.poses_W_C, np.float64)
    pred = trimesh.Trimesh(np.asarray(vertices_W), np.asarray(faces), process=False)
    return evaluate_mesh(
        pred,
        ds.gt_mesh_path,
        trajectory_W_C=poses if frames_used is None else poses[frames_used],
        intrinsics=ds.intrinsics,
        samples=samples,
        seed=seed,
    )


def run_quality(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark described by parsed ``ngm-bench quality`` arguments.

    Returns:
        The record (also appended to the results file unless ``--no-record``).
    """
    import torch

    from ngm_service.bench.speed import setup_profile
    from ngm_service.datasets import open_dataset
    from ngm_service.engine.mapper import Mapper

    log = _Progress(args.quiet)
    t_start = time.perf_counter()
    settings, device = setup_profile(args.profile, args.config, args.device, args.seed)
    ds = open_dataset(args.scene)
    n_frames = len(ds) if args.max_frames is None else min(len(ds), args.max_frames)
    tuned_every, tuned_iters = TUNED_LOCKSTEP.get(args.profile, (None, None))
    every = args.keyframe_every or tuned_every or DEFAULT_KEYFRAME_EVERY
    iters = args.iterations_per_keyframe
    if iters is None:
        iters = (
            tuned_iters if every == tuned_every else settings.training.iterations_per_frame * every
        )
    mapper = Mapper.from_settings(settings, device)
    deadline = None if args.max_minutes is None else args.max_minutes * 60.0
    run = _Run(mapper, iters, deadline, log)
    log(
        f"{args.scene}: {n_frames} frames, keyframe every {every}, {iters} steps per keyframe, "
        f"profile {args.profile} on {device}"
    )
    if args.poses == "gt":
        _run_gt(run, ds, np.arange(n_frames), every)
        if args.final_iterations and not run.truncated:
            run.train(args.final_iterations)
    else:
        _run_drift(run, ds, n_frames, every, args.seed)
    if args.save_state is not None:
        torch.save(mapper.state_dict(), args.save_state)
    voxel = args.voxel_size or settings.queries.mesh_voxel_size_m
    warmup_s = mapper.warm_up_queries(wait=True)
    mesh = mapper.mesh(voxel)
    log(f"mesh: {len(mesh.vertices_W)} vertices, {len(mesh.faces)} faces in {mesh.extract_s:.1f} s")
    frames_used = np.arange(run.last_frame + 1)
    t_eval = time.perf_counter()
    metrics = evaluate_on_dataset(
        mesh.vertices_W, mesh.faces, ds, frames_used, args.samples, args.seed
    )
    st = mapper.status()
    record: dict[str, Any] = {
        "scene": args.scene,
        "profile": args.profile,
        "poses": args.poses,
        "device": str(device),
        "frames": int(run.last_frame + 1),
        "keyframes": st.keyframes,
        "fields": st.fields,
        "iterations": st.iterations,
        "train_s": run.train_s,
        "wall_s": time.perf_counter() - t_start,
        "points_per_s": run.points / run.train_s if run.train_s > 0 else 0.0,
        "model_mb": _model_mb(mapper.bank),
        **{
            k: metrics.get(k)
            for k in ("f1_5cm", "acc_ratio_5cm", "comp_ratio_5cm", "acc_cm", "comp_cm")
        },
        "mesh_s": mesh.extract_s,
        "query_warmup_s": warmup_s,
        "eval_s": time.perf_counter() - t_eval,
        "mesh_vertices": len(mesh.vertices_W),
        "mesh_faces": len(mesh.faces),
        "voxel_size_m": voxel,
        "keyframe_every": every,
        "iterations_per_keyframe": iters,
        "fields_per_step": settings.training.fields_per_step,
        "rays_per_field": settings.training.rays_per_field,
        "truncated": run.truncated,
        "metrics": metrics,
        **run.graph,
    }
    log(
        f"f1_5cm={record['f1_5cm']:.4f} acc={record['acc_cm']:.2f} cm "
        f"comp={record['comp_cm']:.2f} cm wall={record['wall_s']:.0f} s"
    )
    _save(record, mesh, args)
    return record


def _save(record: dict[str, Any], mesh: Any, args: argparse.Namespace) -> None:
    import json

    if args.out is not None:
        from ngm_service.queries.mesh import mesh_to_bytes

        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "mesh.ply").write_bytes(mesh_to_bytes(mesh, "ply"))
        (args.out / "quality.json").write_text(json.dumps(record, indent=1) + "\n")
    if not args.no_record:
        from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

        path = append_result("quality", record, Path(args.results_dir or DEFAULT_RESULTS_DIR))
        record["results_file"] = str(path)
