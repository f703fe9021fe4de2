"""``ngm-bench loop``: map quality around a loop closure, ours vs TSDF vs the single-field ablation.

One simulated SLAM run (``datasets.slam_sim``: odometry drift, one loop closure at the last
frame used, ``--correction gt`` restating every keyframe at its true pose or ``pgo``) gives the
keyframes; their images are rendered once and replayed, in lockstep (``--iterations-per-keyframe``
training steps after each keyframe, as ``ngm-bench quality``), into:

(a) our map with ground-truth poses -> ``ours.f1_gt`` at the loop frame (and
    ``f1_gt_after_steps`` after ``--steps-after`` more steps, the equal-steps reference);
(b) our map with the drifted poses -> F1 just before the closure (``f1_drifted``), right after
    ``Mapper.apply_graph_update`` with no training (``f1_after_update``, its wall time
    ``update_apply_ms`` and the fields moved), and after ``--steps-after`` more steps
    (``f1_after_steps``, taking ``after_steps_s`` of training). With the explicit prior
    (``map.prior``) the update moves every field at once and the priors whose contributors
    moved relative to them are then fused again, as the service does before it serves the next
    mesh and before training goes on: ``f1_after_move`` is the moved map before that,
    ``f1_after_update`` after it (``prior_refused_fields`` in ``prior_refuse_s``);
(c) Open3D TSDF at ``--tsdf-voxel``: fused with the drifted poses, ghosted after the update
    (``f1_ghosted``), then fully re-integrated with the corrected poses (``f1_reintegrated``,
    ``reintegrate_s`` = integration + extraction, best of ``--tsdf-repeats``);
(d) the single-field ablation (:mod:`.single_field`; per keyframe as many training seconds as
    ours spent, or ``--sf-budget steps``) with GT poses (``f1_gt``) and drifted poses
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
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.bench.loop_runs import LoopScenario
from ngm_service.bench.quality import TUNED_LOCKSTEP, _Progress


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
    p.add_argument(
        "--sf-budget",
        choices=("time", "steps"),
        default="time",
        help="single field trains ours' seconds (time) or steps per keyframe",
    )
    p.add_argument("--sf-encoding", choices=("hashgrid", "permutohedral"), default="hashgrid")
    p.add_argument("--correction", choices=("gt", "pgo"), default="gt", help="loop correction")
    p.add_argument("--drift-trans", type=float, default=None, help="drift, m per m travelled")
    p.add_argument("--drift-yaw", type=float, default=None, help="drift, deg per m travelled")
    p.add_argument("--device", default=None, help="auto, cpu or cuda (default: the profile's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drift-seed", type=int, default=None, help="SLAM drift seed (default --seed)")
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
    from ngm_service.bench import loop_baselines as lb
    from ngm_service.bench import loop_runs as lr
    from ngm_service.bench.speed import setup_profile
    from ngm_service.datasets import open_dataset

    log = _Progress(args.quiet)
    t_start = time.perf_counter()
    settings, device = setup_profile(args.profile, args.config, args.device, args.seed)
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
    drift_seed = args.seed if args.drift_seed is None else args.drift_seed
    slam_kw: dict[str, Any] = {"seed": drift_seed, "correction": args.correction}
    if args.drift_trans is not None:
        slam_kw["drift_trans_m_per_m"] = args.drift_trans
    if args.drift_yaw is not None:
        slam_kw["drift_yaw_deg_per_m"] = args.drift_yaw
    sc = lr.load_scenario(ds, n_frames, every, slam_kw)
    log(
        f"{args.scene}: {len(sc.ids)} keyframes (every {every}), loop at frame {sc.loop_id}, "
        f"{iters} steps per keyframe, profile {args.profile} on {device}"
    )
    voxel = args.voxel_size or settings.queries.mesh_voxel_size_m
    ev = lr.Evaluator(ds, voxel, args.samples, args.seed)
    deadline = None if args.max_minutes is None else t_start + 60.0 * args.max_minutes
    ctx = lr.LoopContext(
        ds=ds,
        settings=settings,
        device=device,
        ev=ev,
        log=log,
        iters=iters,
        marks=_marks(sc, args.timeline_points),
        steps_after=args.steps_after,
        tsdf_voxel=args.tsdf_voxel,
        tsdf_repeats=args.tsdf_repeats,
        correction=args.correction,
        sf_margin=args.sf_margin,
        recover_cap_s=args.recover_cap_s,
        deadline=deadline,
        sf_budget=args.sf_budget,
        sf_encoding=args.sf_encoding,
    )
    tsdf = lb.run_tsdf(ctx, sc)
    ours = lr.run_ours(ctx, sc)
    sf = lb.run_single_field(ctx, sc, ours)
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
