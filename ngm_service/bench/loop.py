"""``ngm-bench loop``: map quality around a loop closure, ours vs TSDF vs the single-field ablation.

One simulated SLAM run (``datasets.slam_sim``: odometry drift, one loop closure at the last
frame used, ``--correction gt`` restating every keyframe at its true pose or ``pgo``) gives the
keyframes; their images are rendered once and replayed, in lockstep (``--iterations-per-keyframe``
training steps after each keyframe, as ``ngm-bench quality``), into:

(a) our map with ground-truth poses -> ``ours.f1_gt`` at the loop frame;
(b) our map with the drifted poses -> F1 just before the closure (``f1_drifted``), right after
    ``Mapper.apply_graph_update`` with no training (``f1_after_update``, its wall time
    ``update_apply_ms`` and the fields moved), and after ``--steps-after`` more steps
    (``f1_after_steps``, taking ``after_steps_s`` of training);
(c) Open3D TSDF at ``--tsdf-voxel``: fused with the drifted poses, ghosted after the update
    (``f1_ghosted``), then fully re-integrated with the corrected poses (``f1_reintegrated``,
    ``reintegrate_s`` = integration + extraction, best of ``--tsdf-repeats``);
(d) the single-field ablation (:mod:`.single_field`) with GT poses (``f1_gt``) and drifted poses
    (``f1_after_update``), then retrained with the corrected poses: the F1-over-training-seconds
    ``curve``, ``f1_equal_time`` (after as many training seconds as ours got for its
    ``--steps-after``) and ``recover_s`` (first curve point at >= 0.95 x its GT-pose F1, None when
    the cap ``--recover-cap-s`` or ``--max-minutes`` came first).

Every F1 is the paper protocol (``ngm_service.eval.evaluate_mesh``, 5 cm) against the GT mesh,
culled by the GT trajectory of the frames up to the evaluated keyframe; all three methods are
evaluated at the same keyframes (``timeline``, phases ``drifted``, ``after_update`` and
``after_steps``: ours after its extra steps, the ablation at equal time, TSDF re-integrated).
The record is printed (``--json``) and appended to ``benchmarks/results/<date>-loop.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.bench.quality import TUNED_LOCKSTEP, _keyframe, _Progress

RECOVER_FRACTION = 0.95
"""The ablation has recovered once its F1 reaches this share of its GT-pose F1."""


def add_loop_parser(sub: Any) -> None:
    """Register ``ngm-bench loop`` on the subcommand parsers."""
    p = sub.add_parser("loop", help="quality around a loop closure: ours, TSDF, single field")
    p.add_argument("--scene", required=True, help="looping dataset spec, e.g. synthetic:apartment")
    p.add_argument("--profile", default="cpu", help="settings profile (cpu, paper, ...)")
    p.add_argument("--config", type=Path, default=None, help="extra settings YAML")
    p.add_argument("--keyframe-every", type=int, default=None, help="keyframe stride (frames)")
    p.add_argument("--iterations-per-keyframe", type=int, default=None, help="steps per keyframe")
    p.add_argument("--max-frames", type=int, default=None, help="use the first N frames only")
    p.add_argument("--steps-after", type=int, default=50, help="our extra steps after the update")
    p.add_argument("--max-minutes", type=float, default=None, help="stop the recovery by then")
    p.add_argument("--recover-cap-s", type=float, default=300.0, help="ablation retraining cap")
    p.add_argument("--voxel-size", type=float, default=None, help="mesh voxel of ours/SF, m")
    p.add_argument("--tsdf-voxel", type=float, default=0.02, help="TSDF voxel, m")
    p.add_argument("--tsdf-repeats", type=int, default=3, help="re-integrations timed (best)")
    p.add_argument("--samples", type=int, default=100_000, help="surface samples per mesh")
    p.add_argument("--timeline-points", type=int, default=3, help="evaluations before the loop")
    p.add_argument("--sf-margin", type=float, default=1.0, help="single-field sphere margin, m")
    p.add_argument("--correction", choices=("gt", "pgo"), default="gt", help="loop correction")
    p.add_argument("--drift-trans", type=float, default=None, help="drift, m per m travelled")
    p.add_argument("--drift-yaw", type=float, default=None, help="drift, deg per m travelled")
    p.add_argument("--device", default=None, help="auto, cpu or cuda (default: the profile's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the record as one JSON object")
    p.add_argument("--results-dir", type=Path, default=None, help="default benchmarks/results")
    p.add_argument("--no-record", action="store_true", help="do not append to the results file")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=main)


def main(args: argparse.Namespace) -> int:
    """Run ``ngm-bench loop``: print the record (JSON on stdout) and append it."""
    record = run_loop(args)
    if not args.no_record:
        from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

        path = append_result("loop", record, Path(args.results_dir or DEFAULT_RESULTS_DIR))
        record["results_file"] = str(path)
    if args.json:
        print(json.dumps(record))
    else:
        o, s, t = record["ours"], record["single_field"], record["tsdf"]
        print(
            f"ours gt={o['f1_gt']:.4f} drifted={o['f1_drifted']:.4f} "
            f"after_update={o['f1_after_update']:.4f} ratio={o['ratio_after_update_vs_gt']:.3f} "
            f"apply={record['update_apply_ms']:.1f} ms | tsdf ghosted={t['f1_ghosted']:.4f} "
            f"reintegrated={t['f1_reintegrated']:.4f} in {t['reintegrate_s']:.2f} s | "
            f"single field gt={s['f1_gt']:.4f} after_update={s['f1_after_update']:.4f} "
            f"recover_s={s['recover_s']}"
        )
    return 0


# ------------------------------------------------------------------------------ scenario
@dataclass
class LoopScenario:
    """The keyframes of one simulated SLAM run up to its loop closure, images loaded once.

    Attributes:
        ids: Keyframe ids (= frame indices) in insertion order; the last is the loop frame.
        frames: id -> frame (``T_W_C`` as inserted, i.e. drifted).
        T_W_C_gt: id -> ground-truth pose.
        T_W_C_drifted: id -> pose sent with the insertion.
        update: The loop-closure graph update (``seq``, ``poses``, ``removed``).
    """

    ids: list[int]
    frames: dict[int, Any]
    T_W_C_gt: dict[int, np.ndarray]
    T_W_C_drifted: dict[int, np.ndarray]
    update: Any

    @property
    def loop_id(self) -> int:
        """The loop keyframe (the graph update arrives right after it)."""
        return self.ids[-1]


def load_scenario(ds: Any, n_frames: int, every: int, slam_kw: dict[str, Any]) -> LoopScenario:
    """Simulate SLAM on the first ``n_frames`` frames with the loop closure at the last one.

    Raises:
        ValueError: The run has no loop closure (trajectory not a loop, or too few keyframes).
    """
    from ngm_service.datasets.events import GraphUpdateEvent, KeyframeEvent
    from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam

    n_keyframes = -(-n_frames // every)
    gap = max(1, min(SlamSimConfig.min_loop_gap, n_keyframes // 2))
    loop = n_frames - 1 if n_frames < len(ds) else None
    cfg = SlamSimConfig(keyframe_every=every, loop_frame=loop, min_loop_gap=gap, **slam_kw)
    sc = LoopScenario([], {}, {}, {}, None)
    for ev in simulate_slam(ds, cfg).iter_events(load_frames=True):
        if isinstance(ev, KeyframeEvent):
            sc.ids.append(ev.keyframe_id)
            sc.frames[ev.keyframe_id] = ev.frame
            sc.T_W_C_drifted[ev.keyframe_id] = np.asarray(ev.frame.T_W_C, np.float64).copy()
            sc.T_W_C_gt[ev.keyframe_id] = np.asarray(ev.T_W_C_gt, np.float64).copy()
        elif isinstance(ev, GraphUpdateEvent):
            sc.update = ev
            break
    if sc.update is None:
        raise ValueError(f"{ds.name}: the simulated SLAM run has no loop closure (not a loop?)")
    return sc


# ----------------------------------------------------------------------------- evaluation
class _Evaluator:
    """F1 of meshes at a keyframe: GT-trajectory culling up to that frame; times its calls."""

    def __init__(self, ds: Any, voxel_m: float, samples: int, seed: int) -> None:
        self.ds, self.voxel_m, self.samples, self.seed = ds, voxel_m, samples, seed
        self.mesh_s = 0.0
        self.eval_s = 0.0

    def mapper_f1(self, mapper: Any, keyframe_id: int) -> float:
        t0 = time.perf_counter()
        mesh = mapper.mesh(self.voxel_m)
        self.mesh_s += time.perf_counter() - t0
        return self.f1(mesh.vertices_W, mesh.faces, keyframe_id)

    def f1(self, vertices_W: np.ndarray, faces: np.ndarray, keyframe_id: int) -> float:
        import trimesh

        from ngm_service.eval import evaluate_mesh

        if len(faces) == 0:
            return 0.0
        t0 = time.perf_counter()
        metrics = evaluate_mesh(
            trimesh.Trimesh(np.asarray(vertices_W), np.asarray(faces), process=False),
            self.ds.gt_mesh_path,
            trajectory_W_C=np.asarray(self.ds.poses_W_C, np.float64)[: keyframe_id + 1],
            intrinsics=self.ds.intrinsics,
            samples=self.samples,
            seed=self.seed,
        )
        self.eval_s += time.perf_counter() - t0
        return float(metrics["f1_5cm"])


def _train(mapper: Any, steps: int) -> float:
    """Run ``steps`` training steps; returns their wall time in seconds."""
    t0 = time.perf_counter()
    for _ in range(steps):
        mapper.train_step()
    return time.perf_counter() - t0


def _map(
    mapper: Any,
    sc: LoopScenario,
    poses: dict[int, np.ndarray],
    iters: int,
    marks: set[int],
    ev: _Evaluator,
    log: _Progress,
    name: str,
    on_keyframe: Any = None,
) -> tuple[float, dict[int, float]]:
    """Lockstep ingest of every keyframe with ``poses``; F1 at ``marks``. -> (train s, F1s)."""
    train_s, f1 = 0.0, {}
    for n, kid in enumerate(sc.ids):
        if n == 0 and on_keyframe is not None:
            on_keyframe("first", mapper, kid, poses[kid])
        mapper.add_keyframe(_keyframe(sc.frames[kid], kid, poses[kid]))
        if on_keyframe is not None:
            on_keyframe("added", mapper, kid, poses[kid])
        train_s += _train(mapper, iters)
        if kid in marks:
            f1[kid] = ev.mapper_f1(mapper, kid)
            log(f"{name}: keyframe {kid} ({n + 1}/{len(sc.ids)}) F1 {f1[kid]:.4f}")
        elif n % 5 == 0:
            log(f"{name}: keyframe {kid} ({n + 1}/{len(sc.ids)}) fields={mapper.status().fields}")
    return train_s, f1


def _apply_update(mapper: Any, sc: LoopScenario) -> Any:
    from ngm_service.core.types import GraphUpdate

    upd = sc.update
    return mapper.apply_graph_update(GraphUpdate(upd.seq, upd.poses, tuple(upd.removed)))


# ------------------------------------------------------------------------------- methods
def run_ours(ctx: dict[str, Any], sc: LoopScenario) -> dict[str, Any]:
    """(a) + (b): our map with GT poses, then with drifted poses through the graph update."""
    from ngm_service.engine.mapper import Mapper

    ev, log, iters, marks = ctx["ev"], ctx["log"], ctx["iters"], ctx["marks"]
    gt_map = Mapper.from_settings(ctx["settings"], ctx["device"])
    gt_train_s, _ = _map(gt_map, sc, sc.T_W_C_gt, iters, set(), ev, log, "ours/gt")
    f1_gt = ev.mapper_f1(gt_map, sc.loop_id)
    gt_fields = gt_map.status().fields
    log(f"ours/gt: F1 {f1_gt:.4f} ({gt_fields} fields, {gt_train_s:.0f} s training)")
    del gt_map
    mapper = Mapper.from_settings(ctx["settings"], ctx["device"])
    marks_all = marks | {sc.loop_id}
    train_s, f1 = _map(mapper, sc, sc.T_W_C_drifted, iters, marks_all, ev, log, "ours/drift")
    res = _apply_update(mapper, sc)
    log(f"ours: graph update moved {len(res.fields_moved)} fields in {res.apply_s * 1e3:.2f} ms")
    f1_after = ev.mapper_f1(mapper, sc.loop_id)
    after_s = _train(mapper, ctx["steps_after"])
    f1_steps = ev.mapper_f1(mapper, sc.loop_id)
    log(f"ours: after update F1 {f1_after:.4f}, after {ctx['steps_after']} steps {f1_steps:.4f}")
    return {
        "f1_gt": f1_gt,
        "f1_drifted": f1[sc.loop_id],
        "f1_after_update": f1_after,
        "f1_after_steps": f1_steps,
        "steps_after": ctx["steps_after"],
        "after_steps_s": after_s,
        "ratio_after_update_vs_gt": f1_after / f1_gt if f1_gt > 0 else None,
        "train_s": train_s,
        "gt_train_s": gt_train_s,
        "fields": mapper.status().fields,
        "gt_fields": gt_fields,
        "fields_moved": len(res.fields_moved),
        "update_apply_ms": res.apply_s * 1e3,
        "iterations": mapper.status().iterations,
        "_marks": f1,
    }


def run_single_field(ctx: dict[str, Any], sc: LoopScenario, t_equal_s: float) -> dict[str, Any]:
    """(d): the single-field ablation with GT poses, then drifted, updated and retrained."""
    from ngm_service.bench import single_field as sf

    ev, log, iters, marks = ctx["ev"], ctx["log"], ctx["iters"], ctx["marks"]
    sphere = sf.dataset_sphere(ctx["ds"], ctx["sf_margin"])
    settings = sf.single_field_settings(ctx["settings"], sphere)

    def hook(stage: str, mapper: Any, kid: int, T_W_C: np.ndarray) -> None:
        if stage == "first":
            sf.seed_single_field(mapper, kid, T_W_C, sphere)
        else:
            sf.check_single_field(mapper, kid)

    gt_map = sf.single_field_mapper(settings, ctx["device"])
    gt_train_s, _ = _map(gt_map, sc, sc.T_W_C_gt, iters, set(), ev, log, "sf/gt", hook)
    f1_gt = ev.mapper_f1(gt_map, sc.loop_id)
    log(f"sf/gt: F1 {f1_gt:.4f} (radius {sphere.radius_m:.2f} m, {gt_train_s:.0f} s training)")
    del gt_map
    mapper = sf.single_field_mapper(settings, ctx["device"])
    marks_all = marks | {sc.loop_id}
    train_s, f1 = _map(mapper, sc, sc.T_W_C_drifted, iters, marks_all, ev, log, "sf/drift", hook)
    res = _apply_update(mapper, sc)
    f1_after = ev.mapper_f1(mapper, sc.loop_id)
    moved = len(res.fields_moved)
    log(f"sf: update moved {moved} field(s); F1 {f1[sc.loop_id]:.4f} -> {f1_after:.4f}")
    cap_s = ctx["recover_cap_s"]
    if ctx["deadline"] is not None:
        cap_s = max(0.0, min(cap_s, ctx["deadline"] - time.perf_counter()))
    rec = sf.recovery_curve(
        lambda: _train(mapper, 1),
        lambda: ev.mapper_f1(mapper, sc.loop_id),
        f1_after,
        target=RECOVER_FRACTION * f1_gt,
        first_s=t_equal_s,
        cap_s=cap_s,
        log=log,
    )
    return {
        "f1_gt": f1_gt,
        "f1_drifted": f1[sc.loop_id],
        "f1_after_update": f1_after,
        **rec,
        "recover_target": RECOVER_FRACTION * f1_gt,
        "recover_cap_s": cap_s,
        "train_s": train_s,
        "gt_train_s": gt_train_s,
        "fields": int(mapper.bank.alive.sum()),
        "iterations": mapper.status().iterations,
        "field_steps": int(mapper.bank.iterations[mapper.bank.alive_ids()].sum()),
        "fields_moved": len(res.fields_moved),
        "update_apply_ms": res.apply_s * 1e3,
        "radius_m": sphere.radius_m,
        "center_W": list(sphere.center_W),
        "encoding": settings.map.encoding.model_dump(
            include={"kind", "levels", "log2_table_size", "hash_min_resolution"}
            | {"hash_max_resolution"}
        ),
        "rays_per_step": settings.training.rays_per_field,
        "_marks": f1,
    }


def run_tsdf(ctx: dict[str, Any], sc: LoopScenario) -> dict[str, Any]:
    """(c): TSDF fused with drifted poses, ghosted after the update, then re-integrated."""
    from ngm_service.bench.baselines.tsdf import LoopClosureTsdf, TsdfConfig, fuse

    ev, log = ctx["ev"], ctx["log"]
    cfg = TsdfConfig(voxel_m=ctx["tsdf_voxel"])
    loop = LoopClosureTsdf(cfg)
    f1: dict[int, float] = {}
    for kid in sc.ids:
        loop.add_keyframe(kid, sc.frames[kid])
        if kid in ctx["marks"] | {sc.loop_id}:
            m = loop.mesh().mesh
            f1[kid] = ev.f1(m.vertices, m.faces, kid)
    loop.update_poses(sc.update.poses, sc.update.removed)
    # Best of N: on a shared machine one timing can be several times too slow, which would
    # flatter our time-to-consistent ratio.
    runs = [loop.reintegrate() for _ in range(max(1, ctx["tsdf_repeats"]))]
    fixed = min(runs, key=lambda r: r.total_s)
    f1_fixed = ev.f1(fixed.mesh.vertices, fixed.mesh.faces, sc.loop_id)
    out = {
        "voxel_m": cfg.voxel_m,
        "f1_ghosted": f1[sc.loop_id],
        "f1_reintegrated": f1_fixed,
        "reintegrate_s": fixed.total_s,
        "reintegrate_integrate_s": fixed.integrate_s,
        "reintegrate_extract_s": fixed.extract_s,
        "reintegrate_runs_s": [r.total_s for r in runs],
        "_marks": f1,
    }
    if ctx["correction"] != "gt":  # with "gt" the re-integration is the GT-pose fusion
        frames = [(f.rgb, f.depth_m, f.intrinsics, sc.T_W_C_gt[k]) for k, f in sc.frames.items()]
        ref = fuse(frames, cfg).mesh
        out["f1_gt"] = ev.f1(ref.vertices, ref.faces, sc.loop_id)
    log(f"tsdf: ghosted {f1[sc.loop_id]:.4f}, re-integrated {f1_fixed:.4f} ({fixed.total_s:.2f} s)")
    return out


def _timeline(sc: LoopScenario, ours: dict, sf: dict, tsdf: dict) -> list[dict[str, Any]]:
    """F1 of the three methods at the same keyframes, then at the loop frame after the update."""
    rows: list[dict[str, Any]] = [
        {
            "keyframe": kid,
            "phase": "drifted",
            "ours": ours["_marks"].get(kid),
            "single_field": sf["_marks"].get(kid),
            "tsdf": tsdf["_marks"].get(kid),
        }
        for kid in sorted(ours["_marks"])
    ]
    loop = sc.loop_id
    rows.append(
        {
            "keyframe": loop,
            "phase": "after_update",
            "ours": ours["f1_after_update"],
            "single_field": sf["f1_after_update"],
            "tsdf": tsdf["f1_ghosted"],
        }
    )
    rows.append(
        {
            "keyframe": loop,
            "phase": "after_steps",
            "t_s": ours["after_steps_s"],
            "ours": ours["f1_after_steps"],
            "single_field": sf["f1_equal_time"],
            "tsdf": tsdf["f1_reintegrated"],
        }
    )
    return rows


def _marks(sc: LoopScenario, points: int) -> set[int]:
    """``points`` keyframes spread evenly between the first and the loop keyframe (excluded)."""
    n = len(sc.ids)
    if points <= 0 or n < 3:
        return set()
    return {sc.ids[round(i)] for i in np.linspace(0, n - 1, points + 2)[1:-1]} - {
        sc.ids[0],
        sc.loop_id,
    }


def run_loop(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark described by parsed ``ngm-bench loop`` arguments; returns the record."""
    import torch

    from ngm_service.config import load_settings
    from ngm_service.core.device import choose_device
    from ngm_service.datasets import open_dataset

    log = _Progress(args.quiet)
    t_start = time.perf_counter()
    overrides: dict[str, Any] = {"seed": args.seed}
    if args.device:
        overrides["device"] = args.device
    settings = load_settings(args.profile, args.config, **overrides)
    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    device = choose_device(settings.device)
    if device.type == "cpu":
        from ngm_service.training.allocator import tune_glibc_malloc

        tune_glibc_malloc()
    ds = open_dataset(args.scene)
    if ds.gt_mesh_path is None:
        raise ValueError(f"{args.scene!r} has no ground-truth mesh to evaluate against")
    n_frames = len(ds) if args.max_frames is None else min(len(ds), args.max_frames)
    tuned_every, tuned_iters = TUNED_LOCKSTEP.get(args.profile, (10, None))
    every = args.keyframe_every or tuned_every
    iters = args.iterations_per_keyframe
    if iters is None:
        per_frame = settings.training.iterations_per_frame * every
        iters = tuned_iters if every == tuned_every and tuned_iters else per_frame
    slam_kw: dict[str, Any] = {"seed": args.seed, "correction": args.correction}
    if args.drift_trans is not None:
        slam_kw["drift_trans_m_per_m"] = args.drift_trans
    if args.drift_yaw is not None:
        slam_kw["drift_yaw_deg_per_m"] = args.drift_yaw
    sc = load_scenario(ds, n_frames, every, slam_kw)
    log(
        f"{args.scene}: {len(sc.ids)} keyframes (every {every}), loop at frame {sc.loop_id}, "
        f"{iters} steps per keyframe, profile {args.profile} on {device}"
    )
    voxel = args.voxel_size or settings.queries.mesh_voxel_size_m
    ev = _Evaluator(ds, voxel, args.samples, args.seed)
    deadline = None if args.max_minutes is None else t_start + 60.0 * args.max_minutes
    ctx = {
        "ds": ds,
        "settings": settings,
        "device": device,
        "ev": ev,
        "log": log,
        "iters": iters,
        "marks": _marks(sc, args.timeline_points),
        "steps_after": args.steps_after,
        "tsdf_voxel": args.tsdf_voxel,
        "tsdf_repeats": args.tsdf_repeats,
        "correction": args.correction,
        "sf_margin": args.sf_margin,
        "recover_cap_s": args.recover_cap_s,
        "deadline": deadline,
    }
    tsdf = run_tsdf(ctx, sc)
    ours = run_ours(ctx, sc)
    sf = run_single_field(ctx, sc, ours["after_steps_s"])
    apply_ms = ours["update_apply_ms"]
    record: dict[str, Any] = {
        "bench": "loop",
        "scene": args.scene,
        "profile": args.profile,
        "device": str(device),
        "frames": int(sc.loop_id + 1),
        "keyframes": len(sc.ids),
        "fields": ours["fields"],
        "update_apply_ms": apply_ms,
        "ours": {k: v for k, v in ours.items() if not k.startswith("_")},
        "tsdf": {k: v for k, v in tsdf.items() if not k.startswith("_")},
        "single_field": {k: v for k, v in sf.items() if not k.startswith("_")},
        "timeline": _timeline(sc, ours, sf, tsdf),
        "time_to_consistent_ratio": tsdf["reintegrate_s"] / (apply_ms / 1e3)
        if apply_ms > 0
        else None,
        "loop_frame": sc.loop_id,
        "keyframe_every": every,
        "iterations_per_keyframe": iters,
        "voxel_size_m": voxel,
        "samples": args.samples,
        "slam": {"keyframe_every": every, **slam_kw},
        "mesh_s": ev.mesh_s,
        "eval_s": ev.eval_s,
        "wall_s": time.perf_counter() - t_start,
    }
    log(f"done in {record['wall_s']:.0f} s (mesh {ev.mesh_s:.0f} s, eval {ev.eval_s:.0f} s)")
    return record
