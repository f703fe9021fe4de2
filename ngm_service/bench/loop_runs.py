"""The three maps of ``ngm-bench loop`` (see :mod:`.loop`): ours, TSDF, the single-field ablation.

Each runner replays the same :class:`LoopScenario` (keyframes rendered once) in lockstep and
returns its part of the record; keys starting with ``_`` are internal (F1 at the timeline marks).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ngm_service.bench.quality import _Progress, dataset_keyframe, evaluate_on_dataset

RECOVER_FRACTION = 0.95
"""The ablation has recovered once its F1 reaches this share of its GT-pose F1."""


@dataclass
class LoopContext:
    """What every runner needs: data, settings, budgets, the evaluator and the log.

    Attributes:
        ds: The dataset (GT mesh and trajectory for the evaluation).
        settings: Base ``NgmSettings`` (the profile).
        device: Torch device of the maps.
        ev: The shared :class:`Evaluator`.
        log: Progress sink.
        iters: Training steps after each keyframe.
        marks: Keyframe ids (before the loop keyframe) evaluated for the timeline.
        steps_after: Our extra steps after the update.
        tsdf_voxel: TSDF voxel, metres.
        tsdf_repeats: Timed re-integrations (the best counts).
        correction: ``"gt"`` or ``"pgo"`` (of the simulated loop closure).
        sf_margin: Single-field sphere margin, metres.
        recover_cap_s: Cap of the ablation's retraining, seconds.
        deadline: ``time.perf_counter()`` value that also ends the retraining, or None.
        sf_budget: ``"time"`` (the ablation trains as many seconds per keyframe as ours) or
            ``"steps"`` (as many steps).
        sf_encoding: Encoding of the single field (``hashgrid`` or ``permutohedral``).
    """

    ds: Any
    settings: Any
    device: Any
    ev: Evaluator
    log: _Progress
    iters: int
    marks: set[int]
    steps_after: int
    tsdf_voxel: float = 0.02
    tsdf_repeats: int = 3
    correction: str = "gt"
    sf_margin: float = 1.0
    recover_cap_s: float = 300.0
    deadline: float | None = None
    sf_budget: str = "time"
    sf_encoding: str = "hashgrid"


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
class Evaluator:
    """F1 of meshes at a keyframe: GT-trajectory culling up to that frame; times its calls."""

    def __init__(self, ds: Any, voxel_m: float, samples: int, seed: int) -> None:
        self.ds, self.voxel_m, self.samples, self.seed = ds, voxel_m, samples, seed
        self.mesh_s = self.eval_s = 0.0
        self.last_mesh_s = self.last_eval_s = 0.0

    def mapper_f1(self, mapper: Any, keyframe_id: int) -> float:
        """F1 (5 cm) of the mapper's mesh at the evaluator's voxel size."""
        t0 = time.perf_counter()
        mesh = mapper.mesh(self.voxel_m)
        self.last_mesh_s = time.perf_counter() - t0
        self.mesh_s += self.last_mesh_s
        return self.f1(mesh.vertices_W, mesh.faces, keyframe_id)

    def f1(self, vertices_W: np.ndarray, faces: np.ndarray, keyframe_id: int) -> float:
        """F1 (5 cm) of a world-frame mesh; culled by the GT frames up to ``keyframe_id``."""
        t0 = time.perf_counter()
        frames = np.arange(keyframe_id + 1)
        metrics = evaluate_on_dataset(vertices_W, faces, self.ds, frames, self.samples, self.seed)
        self.last_eval_s = time.perf_counter() - t0
        self.eval_s += self.last_eval_s
        return float(metrics["f1_5cm"])

    def cost(self) -> str:
        """Seconds of the last mesh and evaluation, for progress lines."""
        return f"(mesh {self.last_mesh_s:.1f} s, eval {self.last_eval_s:.1f} s)"


def _train(mapper: Any, steps: int) -> float:
    """Run ``steps`` training steps; returns their wall time in seconds."""
    t0 = time.perf_counter()
    for _ in range(steps):
        mapper.train_step()
    return time.perf_counter() - t0


@dataclass
class _MapRun:
    """What a lockstep replay spent and measured."""

    train_s: float
    f1: dict[int, float]
    keyframe_s: dict[int, float]


def _spend(mapper: Any, budget: int | float) -> float:
    """``int``: that many steps; ``float``: steps until that many seconds (at least one)."""
    if isinstance(budget, int):
        return _train(mapper, budget)
    spent = _train(mapper, 1)
    while spent < budget:
        spent += _train(mapper, 1)
    return spent


def _map(
    mapper: Any,
    sc: LoopScenario,
    poses: dict[int, np.ndarray],
    budget: int | dict[int, float],
    marks: set[int],
    ev: Evaluator,
    log: _Progress,
    name: str,
    on_keyframe: Any = None,
) -> _MapRun:
    """Lockstep ingest of every keyframe with ``poses``; F1 at ``marks``.

    ``budget``: training steps after each keyframe, or seconds per keyframe id (time-matched).
    """
    run = _MapRun(0.0, {}, {})
    for n, kid in enumerate(sc.ids):
        if n == 0 and on_keyframe is not None:
            on_keyframe("first", mapper, kid, poses[kid])
        mapper.add_keyframe(dataset_keyframe(sc.frames[kid], kid, poses[kid]))
        if on_keyframe is not None:
            on_keyframe("added", mapper, kid, poses[kid])
        spent = _spend(mapper, budget if isinstance(budget, int) else float(budget[kid]))
        run.keyframe_s[kid] = spent
        run.train_s += spent
        if kid in marks:
            run.f1[kid] = ev.mapper_f1(mapper, kid)
            log(f"{name}: keyframe {kid} ({n + 1}/{len(sc.ids)}) F1 {run.f1[kid]:.4f} {ev.cost()}")
        elif n % 5 == 0:
            log(f"{name}: keyframe {kid} ({n + 1}/{len(sc.ids)}) fields={mapper.status().fields}")
    return run


def _refuse_all(mapper: Any) -> float:
    """Fuse every prior the update left stale again, as the service does before it serves the
    next mesh or render and before training goes on; returns the seconds it took."""
    t0 = time.perf_counter()
    while mapper.maintain_prior(8):
        pass
    return time.perf_counter() - t0


def _apply_update(mapper: Any, sc: LoopScenario) -> Any:
    from ngm_service.core.types import GraphUpdate

    upd = sc.update
    return mapper.apply_graph_update(GraphUpdate(upd.seq, upd.poses, tuple(upd.removed)))


# ------------------------------------------------------------------------------- methods
def run_ours(ctx: LoopContext, sc: LoopScenario) -> dict[str, Any]:
    """(a) + (b): our map with GT poses, then with drifted poses through the graph update."""
    from ngm_service.engine.mapper import Mapper

    ev, log, iters, marks = ctx.ev, ctx.log, ctx.iters, ctx.marks
    gt_map = Mapper.from_settings(ctx.settings, ctx.device)
    gt_run = _map(gt_map, sc, sc.T_W_C_gt, iters, set(), ev, log, "ours/gt")
    gt_train_s = gt_run.train_s
    f1_gt = ev.mapper_f1(gt_map, sc.loop_id)
    gt_fields = gt_map.status().fields
    log(f"ours/gt: F1 {f1_gt:.4f} ({gt_fields} fields, {gt_train_s:.0f} s training) {ev.cost()}")
    _train(gt_map, ctx.steps_after)  # the reference for f1_after_steps: equal steps
    f1_gt_steps = ev.mapper_f1(gt_map, sc.loop_id)
    del gt_map
    mapper = Mapper.from_settings(ctx.settings, ctx.device)
    marks_all = marks | {sc.loop_id}
    run = _map(mapper, sc, sc.T_W_C_drifted, iters, marks_all, ev, log, "ours/drift")
    train_s, f1 = run.train_s, run.f1
    res = _apply_update(mapper, sc)
    log(f"ours: graph update moved {len(res.fields_moved)} fields in {res.apply_s * 1e3:.2f} ms")
    stale = mapper.prior_stale
    f1_moved = ev.mapper_f1(mapper, sc.loop_id) if stale else None
    refuse_s = _refuse_all(mapper)
    if stale:
        log(f"ours: moved F1 {f1_moved:.4f}; {stale} stale priors fused again in {refuse_s:.2f} s")
    f1_after = ev.mapper_f1(mapper, sc.loop_id)
    after_s = _train(mapper, ctx.steps_after)
    f1_steps = ev.mapper_f1(mapper, sc.loop_id)
    log(f"ours: after update F1 {f1_after:.4f}, after {ctx.steps_after} steps {f1_steps:.4f}")
    return {
        "f1_gt": f1_gt,
        "f1_drifted": f1[sc.loop_id],
        "f1_after_update": f1_after,
        "f1_after_steps": f1_steps,
        "f1_gt_after_steps": f1_gt_steps,
        "steps_after": ctx.steps_after,
        "after_steps_s": after_s,
        "ratio_after_update_vs_gt": f1_after / f1_gt if f1_gt > 0 else None,
        "f1_after_move": f1_moved if stale else f1_after,
        "ratio_after_move_vs_gt": (f1_moved if stale else f1_after) / f1_gt if f1_gt > 0 else None,
        "prior_refused_fields": stale,
        "prior_refuse_s": refuse_s,
        "train_s": train_s,
        "gt_train_s": gt_train_s,
        "fields": mapper.status().fields,
        "gt_fields": gt_fields,
        "fields_moved": len(res.fields_moved),
        "update_apply_ms": res.apply_s * 1e3,
        "iterations": mapper.status().iterations,
        "_marks": f1,
        "_keyframe_s_gt": gt_run.keyframe_s,
        "_keyframe_s_drift": run.keyframe_s,
    }
