"""The runs behind the demo plan (docs/demo.md): one map, no service, F1 at each checkpoint.

Replays ``ngm_service.demo.timeline_for(plan)`` straight into a ``Mapper`` (lockstep: a fixed
number of training steps after each keyframe) with ground-truth or drifted poses. With drifted
poses it scores the mesh just before the loop-closure graph update and just after it (fields
moved, no training yet), then the final map. Frame poses are not streamed, so the observed-field
set follows the keyframes only (the service also follows the tracking poses).

Run, e.g. the demo's drift run and its reference::

    python benchmarks/demo_tuning.py --poses drift
    python benchmarks/demo_tuning.py --poses gt
    python benchmarks/demo_tuning.py --poses drift --loop-frame -1 --seed 0   # closure at the end

Each checkpoint prints one JSON line (F1, accuracy and completion ratios at 5 cm, fields,
median and least training steps per field, training seconds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections import Counter

import numpy as np


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--poses", choices=["gt", "drift"], default="drift")
    p.add_argument("--spec", default=None, help="dataset spec (default: the demo's)")
    p.add_argument("--every", type=int, default=None, help="keyframe every N frames")
    p.add_argument("--iters", type=int, default=None, help="training steps per keyframe")
    p.add_argument("--loop-frame", type=int, default=None, help="-1: the last frame")
    p.add_argument("--seed", type=int, default=None, help="drift seed")
    p.add_argument("--drift-trans", type=float, default=None, help="metres per metre")
    p.add_argument("--drift-yaw", type=float, default=None, help="degrees per metre")
    p.add_argument("--fields", type=int, default=None, help="training.fields_per_step")
    p.add_argument("--rays", type=int, default=None, help="training.rays_per_field")
    p.add_argument("--lr", type=float, default=None, help="training.learning_rate")
    p.add_argument("--final", default="0", help="extra steps at the end, cumulative: 0,200,400")
    return p


def _plan(args: argparse.Namespace):
    from ngm_service.demo import FULL

    training = dict(FULL.training)
    for key, value in (
        ("fields_per_step", args.fields),
        ("rays_per_field", args.rays),
        ("learning_rate", args.lr),
    ):
        if value is not None:
            training[key] = value
    changes = {
        "spec": args.spec,
        "keyframe_every": args.every,
        "iterations_per_keyframe": args.iters,
        "drift_seed": args.seed,
        "drift_trans_m_per_m": args.drift_trans,
        "drift_yaw_deg_per_m": args.drift_yaw,
    }
    plan = dataclasses.replace(FULL, training=training)
    plan = dataclasses.replace(plan, **{k: v for k, v in changes.items() if v is not None})
    if args.loop_frame is not None:
        loop = None if args.loop_frame < 0 else args.loop_frame
        plan = dataclasses.replace(plan, loop_frame=loop)
    return plan


def main() -> None:
    """Run one map and print a JSON line per checkpoint."""
    from ngm_service.bench.quality import dataset_keyframe, evaluate_on_dataset
    from ngm_service.config import load_settings
    from ngm_service.core.types import GraphUpdate
    from ngm_service.demo import demo_settings, drift_at_closure, timeline_for
    from ngm_service.engine.mapper import Mapper
    from ngm_service.training.allocator import tune_glibc_malloc

    args = _parser().parse_args()
    tune_glibc_malloc()
    plan = _plan(args)
    settings = demo_settings(load_settings("cpu"), "tuning", plan)
    dataset, timeline = timeline_for(plan)
    mapper = Mapper.from_settings(settings, "cpu")
    touched: Counter[int] = Counter()
    clock = {"train_s": 0.0}

    def train(steps: int) -> None:
        t0 = time.perf_counter()
        for _ in range(steps):
            touched.update(mapper.train_step().touched_field_ids)
        clock["train_s"] += time.perf_counter() - t0

    def score(tag: str) -> None:
        mapper.warm_up_queries(wait=True)
        mesh = mapper.mesh(plan.voxel_size_m)
        m = evaluate_on_dataset(mesh.vertices_W, mesh.faces, dataset, samples=plan.eval_samples)
        st = mapper.status()
        steps = np.array([touched[i] for i in range(st.fields)] or [0])
        row = {
            "tag": tag,
            "poses": args.poses,
            "iterations": st.iterations,
            "fields": st.fields,
            "f1_5cm": round(m["f1_5cm"], 4),
            "acc_ratio_5cm": round(m["acc_ratio_5cm"], 3),
            "comp_ratio_5cm": round(m["comp_ratio_5cm"], 3),
            "steps_per_field_median": float(np.median(steps)),
            "steps_per_field_min": int(steps.min()),
            "train_s": round(clock["train_s"], 1),
        }
        print(json.dumps(row), flush=True)

    steps = plan.iterations_per_keyframe or settings.training.iterations_per_frame
    print(json.dumps({"plan": dataclasses.asdict(plan), "drift": drift_at_closure(timeline)}))
    for event in timeline.iter_events(load_frames=True):
        kind = type(event).__name__
        if kind == "KeyframeEvent":
            T_W_C = event.T_W_C_gt if args.poses == "gt" else event.frame.T_W_C
            mapper.add_keyframe(dataset_keyframe(event.frame, event.keyframe_id, T_W_C))
            train(steps)
        elif kind == "GraphUpdateEvent" and args.poses == "drift":
            score("before_closure")
            mapper.apply_graph_update(GraphUpdate(event.seq, event.poses, tuple(event.removed)))
            score("after_closure_no_training")
    done = 0
    for total in (int(x) for x in args.final.split(",")):
        train(total - done)
        done = total
        score(f"final+{total}")


if __name__ == "__main__":
    main()
