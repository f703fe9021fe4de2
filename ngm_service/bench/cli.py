"""``ngm-bench``: benchmarks of the method and the service (``live``, ``suite``, ``quality``,
``query``, ``loop``, ``speed``, ``scale``, ``ablation``, ``soak``, ``first-start``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ngm_service.bench.ablation import add_ablation_parser
from ngm_service.bench.first_start import add_first_start_parser
from ngm_service.bench.live import add_live_parser
from ngm_service.bench.loop import add_loop_parser
from ngm_service.bench.scale import add_scale_parser
from ngm_service.bench.slam import add_slam_parser
from ngm_service.bench.soak import add_soak_parser
from ngm_service.bench.speed import add_speed_parser
from ngm_service.bench.suite import add_suite_parser

NOT_IMPLEMENTED: tuple[str, ...] = ()
EXIT_NOT_IMPLEMENTED = 3


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of every subcommand."""
    parser = argparse.ArgumentParser(prog="ngm-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    q = sub.add_parser("quality", help="map a dataset in-process, mesh it, evaluate the mesh")
    q.add_argument(
        "--scene",
        required=True,
        help="dataset spec, e.g. replica:PATH or synthetic:room?frames=60&width=160&height=120",
    )
    q.add_argument("--profile", default="cpu", help="settings profile (cpu, paper, ...)")
    q.add_argument("--config", type=Path, default=None, help="extra settings YAML")
    q.add_argument(
        "--poses",
        choices=("gt", "drift-closed"),
        default="gt",
        help="ground-truth poses, or simulated drift + loop-closure graph update",
    )
    q.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="stop ingesting after this many minutes (then mesh and evaluate)",
    )
    q.add_argument(
        "--keyframe-every",
        type=int,
        default=None,
        help="a keyframe every N frames (default: the profile's)",
    )
    q.add_argument(
        "--iterations-per-keyframe",
        type=int,
        default=None,
        help="training steps after each keyframe (default: the profile's)",
    )
    q.add_argument("--max-frames", type=int, default=None, help="use the first N frames only")
    q.add_argument("--voxel-size", type=float, default=None, help="mesh voxel, metres")
    q.add_argument("--samples", type=int, default=200_000, help="surface samples per mesh")
    q.add_argument(
        "--final-iterations",
        type=int,
        default=0,
        help="extra training steps after the last keyframe (gt poses only)",
    )
    q.add_argument("--device", default=None, help="auto, cpu or cuda (default: the profile's)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--json", action="store_true", help="print the record as one JSON object")
    q.add_argument("--out", type=Path, default=None, help="folder for the mesh and the record")
    q.add_argument(
        "--results-dir",
        type=Path,
        default=None,
        help="where <date>-quality.json is appended (default benchmarks/results)",
    )
    q.add_argument("--no-record", action="store_true", help="do not append to the results file")
    q.add_argument(
        "--save-state",
        type=Path,
        default=None,
        help="torch.save the final Mapper state_dict here (for later analysis)",
    )
    q.add_argument("--quiet", action="store_true", help="no progress on stderr")
    qq = sub.add_parser("query", help="ingest and SDF latency of a running service over Zenoh")
    qq.add_argument("--connect", required=True, help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    qq.add_argument("--map-id", default="default")
    qq.add_argument("--keyframes", type=int, default=300, help="640x480 keyframes sent (0: none)")
    qq.add_argument(
        "--sizes", default="1,1000,100000", help="comma-separated SDF point counts to time"
    )
    qq.add_argument("--repeats", type=int, default=None, help="queries per size (default 200/30)")
    qq.add_argument("--json", action="store_true", help="print the JSON record")
    qq.add_argument("--no-record", action="store_true", help="do not append to benchmarks/results")
    add_speed_parser(sub)
    add_scale_parser(sub)
    add_loop_parser(sub)
    add_live_parser(sub)
    add_suite_parser(sub)
    add_ablation_parser(sub)
    add_soak_parser(sub)
    add_first_start_parser(sub)
    add_slam_parser(sub)
    for name in NOT_IMPLEMENTED:
        s = sub.add_parser(name, help="not implemented yet")
        s.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ngm-bench`` console script."""
    args = build_parser().parse_args(argv)
    if args.command in NOT_IMPLEMENTED:
        print(f"ngm-bench {args.command}: not implemented yet", file=sys.stderr)
        return EXIT_NOT_IMPLEMENTED
    if args.command in (
        "speed", "scale", "loop", "live", "suite", "ablation", "soak", "first-start", "slam"
    ):  # fmt: skip
        return args.run(args) or 0
    if args.command == "query":
        return _query(args)
    from ngm_service.bench.quality import run_quality

    record = run_quality(args)
    if args.json:
        print(json.dumps(record))
    else:
        keys = ("scene", "poses", "keyframes", "fields", "wall_s", "f1_5cm", "acc_cm", "comp_cm")
        print("  ".join(f"{k}={record.get(k)}" for k in keys))
    return 0


def _query(args: argparse.Namespace) -> int:
    """``ngm-bench query``: latency record of a running service."""
    from ngm_service.bench.baselines.results import append_result
    from ngm_service.transport.bench_query import measure_query_latency

    sizes = tuple(int(n) for n in args.sizes.split(","))
    repeats = {n: args.repeats for n in sizes} if args.repeats else None
    record = measure_query_latency(
        args.connect, args.map_id, sizes=sizes, repeats=repeats, keyframes=args.keyframes
    )
    if not args.no_record:
        append_result("query", record)
    print(json.dumps(record) if args.json else json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
