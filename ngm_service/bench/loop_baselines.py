"""The two baselines of ``ngm-bench loop`` (see :mod:`.loop`): TSDF fusion (ghosted by the
update, then re-integrated) and the single-field ablation (drifted, updated, retrained).

They replay the same :class:`~.loop_runs.LoopScenario` as our map (:func:`.loop_runs.run_ours`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ngm_service.bench.loop_runs import (
    RECOVER_FRACTION,
    LoopContext,
    LoopScenario,
    _apply_update,
    _map,
    _train,
)


def run_single_field(ctx: LoopContext, sc: LoopScenario, ours: dict[str, Any]) -> dict[str, Any]:
    """(d): the single-field ablation with GT poses, then drifted, updated and retrained.

    With ``ctx.sf_budget == "time"`` each keyframe gets the training seconds our map spent on
    it (GT run for GT run, drifted for drifted); with ``"steps"`` the same steps.
    """
    from ngm_service.bench import single_field as sf

    ev, log, marks = ctx.ev, ctx.log, ctx.marks
    timed = ctx.sf_budget == "time"
    budget_gt = ours["_keyframe_s_gt"] if timed else ctx.iters
    budget_drift = ours["_keyframe_s_drift"] if timed else ctx.iters
    sphere = sf.dataset_sphere(ctx.ds, ctx.sf_margin)
    settings = sf.single_field_settings(ctx.settings, sphere, ctx.sf_encoding)

    def hook(stage: str, mapper: Any, kid: int, T_W_C: np.ndarray) -> None:
        if stage == "first":
            sf.seed_single_field(mapper, kid, T_W_C, sphere)
        else:
            sf.check_single_field(mapper, kid)

    gt_map = sf.single_field_mapper(settings, ctx.device)
    gt_train_s = _map(gt_map, sc, sc.T_W_C_gt, budget_gt, set(), ev, log, "sf/gt", hook).train_s
    gt_steps = gt_map.status().iterations
    f1_gt = ev.mapper_f1(gt_map, sc.loop_id)
    log(f"sf/gt: F1 {f1_gt:.4f} (radius {sphere.radius_m:.2f} m, {gt_train_s:.0f} s training)")
    del gt_map
    mapper = sf.single_field_mapper(settings, ctx.device)
    marks_all = marks | {sc.loop_id}
    run = _map(mapper, sc, sc.T_W_C_drifted, budget_drift, marks_all, ev, log, "sf/drift", hook)
    train_s, f1 = run.train_s, run.f1
    steps_drift = mapper.status().iterations
    res = _apply_update(mapper, sc)
    f1_after = ev.mapper_f1(mapper, sc.loop_id)
    moved = len(res.fields_moved)
    log(f"sf: update moved {moved} field(s); F1 {f1[sc.loop_id]:.4f} -> {f1_after:.4f}")
    cap_s = ctx.recover_cap_s
    if ctx.deadline is not None:
        cap_s = max(0.0, min(cap_s, ctx.deadline - time.perf_counter()))
    rec = sf.recovery_curve(
        lambda: _train(mapper, 1),
        lambda: ev.mapper_f1(mapper, sc.loop_id),
        f1_after,
        target=RECOVER_FRACTION * f1_gt,
        first_s=ours["after_steps_s"],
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
        "budget": ctx.sf_budget,
        "train_s": train_s,
        "gt_train_s": gt_train_s,
        "steps_before_update": steps_drift,
        "gt_steps": gt_steps,
        "fields": int(mapper.bank.alive.sum()),
        "iterations": mapper.status().iterations,
        "field_steps": int(mapper.bank.iterations[mapper.bank.alive_ids()].sum()),
        "fields_moved": len(res.fields_moved),
        "update_apply_ms": res.apply_s * 1e3,
        "radius_m": sphere.radius_m,
        "center_W": list(sphere.center_W),
        "encoding": settings.map.encoding.model_dump(
            include={"kind", "levels", "log2_table_size", "hash_min_resolution"}
            | {"hash_max_resolution", "coarsest_scale", "finest_scale"}
        ),
        "rays_per_step": settings.training.rays_per_field,
        "_marks": f1,
    }


def run_tsdf(ctx: LoopContext, sc: LoopScenario) -> dict[str, Any]:
    """(c): TSDF fused with drifted poses, ghosted after the update, then re-integrated."""
    from ngm_service.bench.baselines.tsdf import LoopClosureTsdf, TsdfConfig, fuse

    ev, log = ctx.ev, ctx.log
    cfg = TsdfConfig(voxel_m=ctx.tsdf_voxel)
    loop = LoopClosureTsdf(cfg)
    f1: dict[int, float] = {}
    for kid in sc.ids:
        loop.add_keyframe(kid, sc.frames[kid])
        if kid in ctx.marks | {sc.loop_id}:
            m = loop.mesh().mesh
            f1[kid] = ev.f1(m.vertices, m.faces, kid)
    loop.update_poses(sc.update.poses, sc.update.removed)
    # Best of N: on a shared machine one timing can be several times too slow, which would
    # flatter our time-to-consistent ratio.
    runs = [loop.reintegrate() for _ in range(max(1, ctx.tsdf_repeats))]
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
    if ctx.correction != "gt":  # with "gt" the re-integration is the GT-pose fusion
        frames = [(f.rgb, f.depth_m, f.intrinsics, sc.T_W_C_gt[k]) for k, f in sc.frames.items()]
        ref = fuse(frames, cfg).mesh
        out["f1_gt"] = ev.f1(ref.vertices, ref.faces, sc.loop_id)
    log(f"tsdf: ghosted {f1[sc.loop_id]:.4f}, re-integrated {f1_fixed:.4f} ({fixed.total_s:.2f} s)")
    return out
