"""``ngm-eval``: the paper's mesh metrics for one predicted mesh against a GT mesh.

Example::

    ngm-eval --pred pred.ply --gt gt.ply --trajectory traj.txt --intrinsics cam.json --json

prints one JSON object with exactly the keys of ``metrics.METRIC_KEYS`` (non-finite values as
``null``). Without ``--json`` a table is printed instead.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ngm-eval``."""
    p = argparse.ArgumentParser(
        prog="ngm-eval",
        description="Accuracy / completion / F1 of a predicted mesh (paper protocol).",
    )
    p.add_argument("--pred", required=True, help="predicted mesh (PLY/OBJ/...), GT world frame")
    p.add_argument("--gt", required=True, help="ground-truth mesh")
    p.add_argument(
        "--trajectory",
        help="GT poses: traj.txt (4x4 per line), TUM .txt, .log "
        "or .npy [N,4,4]; enables frustum/occlusion culling",
    )
    p.add_argument(
        "--intrinsics",
        help="JSON {fx, fy, cx, cy, width, height} "
        "(or a Replica cam_params.json); required with --trajectory",
    )
    p.add_argument("--no-cull", action="store_true", help="skip culling and subdivision")
    p.add_argument("--align", action="store_true", help="point-to-plane ICP onto the GT first")
    p.add_argument("--samples", type=int, default=200_000, help="surface samples per mesh")
    p.add_argument("--seed", type=int, default=0, help="sampling seed")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ngm-eval`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    from ngm_service.eval.io import load_intrinsics, load_trajectory
    from ngm_service.eval.metrics import evaluate_mesh

    if args.trajectory and not args.intrinsics:
        print("ngm-eval: --trajectory needs --intrinsics", file=sys.stderr)
        return 2
    traj = load_trajectory(args.trajectory) if args.trajectory else None
    intr = load_intrinsics(args.intrinsics) if args.intrinsics else None
    t0 = time.perf_counter()
    result = evaluate_mesh(
        args.pred,
        args.gt,
        trajectory_W_C=traj,
        intrinsics=intr,
        cull=not args.no_cull,
        align=args.align,
        samples=args.samples,
        seed=args.seed,
    )
    clean = {k: (v if math.isfinite(v) else None) for k, v in result.items()}
    if args.json:
        print(json.dumps(clean, allow_nan=False))
    else:
        for k, v in clean.items():
            print(f"{k:>16}: {'n/a' if v is None else f'{v:.4f}'}")
        print(f"{'time_s':>16}: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
