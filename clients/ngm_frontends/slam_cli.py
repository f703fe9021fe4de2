"""The ``ngm-slam`` console script: a recording in, a map and a trajectory out.

Example:
    ngm-service serve &
    ngm-slam 'synthetic:apartment?rooms=2&noise=1' --rate 30 --trajectory-out traj.txt

The dataset's own poses are never read (``ngm-bench slam`` scores them against ground
truth); see ``ngm_frontends.slam`` for the method.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ngm_client import NgmClient, NgmError, warming_note
from ngm_frontends.slam import Frontend, SlamConfig, SlamStats, TrackingLost, paced
from ngm_frontends.slam_sender import OrderedSender
from ngm_frontends.slam_tracking import TrackingConfig, set_process_openmp_threads


def run(client: NgmClient, dataset: Any, cfg: SlamConfig, rate_hz: float | None,
        progress: bool = True) -> tuple[SlamStats, str | None]:  # fmt: skip
    """Track ``dataset`` and send its keyframes and poses through ``client``; returns the
    statistics and, where tracking was lost for good, why. Keyframes and graph updates leave
    in order from a thread of their own (``slam_sender``): tracking does not wait for their
    acks."""
    from tqdm import tqdm

    sender = OrderedSender()

    def add_keyframe(kid: int, frame: Any, T_W_C: Any) -> None:
        client.add_keyframe(
            kid, frame.rgb, frame.depth_m, frame.intrinsics, T_W_C,
            timestamp_s=float(frame.timestamp_s),
        )  # fmt: skip

    def send_keyframe(kid: int, frame: Any, T_W_C: Any) -> None:
        sender.submit(add_keyframe, kid, frame, np.array(T_W_C, np.float64))

    def send_pose(frame: Any, T_W_C: Any) -> None:
        client.send_frame_pose(
            T_W_C, frame_index=int(frame.index), timestamp_s=float(frame.timestamp_s)
        )

    def send_graph(seq: int, poses_W_C: dict, edges: list) -> None:
        sender.submit(lambda: client.update_graph(seq, poses_W_C, edges=edges))

    front = Frontend(send_keyframe, send_pose, cfg, send_graph)
    t0 = time.perf_counter()
    stopped = None
    bar = tqdm(total=len(dataset), unit="fr", disable=not progress, file=sys.stderr,
               desc="slam", dynamic_ncols=True)  # fmt: skip
    with bar:
        try:
            note = (lambda msg: tqdm.write(msg, file=sys.stderr)) if progress else None
            for frame in paced(dataset, rate_hz, front.stats, note=note):
                front.process(frame)
                bar.n = int(frame.index) + 1
                s = front.stats
                bar.set_postfix(kf=s.keyframes, lost=s.lost, skipped=s.skipped, refresh=False)
                bar.update(0)
        except TrackingLost as exc:
            stopped = str(exc)
        finally:
            front.finish()
            sender.close(timeout_s=_SEND_DRAIN_S)
    s = front.stats
    s.wall_s = time.perf_counter() - t0
    s.send_s, s.send_blocked_s = sender.send_s, sender.blocked_s
    return s, stopped


_SEND_DRAIN_S = 600.0
"""How long the end of a run waits for the keyframes still queued to be stored."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ngm-slam",
        description="Map an RGB-D recording without poses: track it with RGB-D odometry and "
        "stream its keyframes to an NGM service (the recording's poses are not read).",
    )
    p.add_argument("spec", help="dataset spec, e.g. 'synthetic:room?noise=1' or tum:PATH")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="Zenoh router endpoint")
    p.add_argument("--map-id", default="default")
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="camera rate, Hz: frames it cannot keep up with are skipped",
    )
    p.add_argument("--mesh-out", default=None, help="write the final mesh (PLY) here")
    p.add_argument("--voxel-size", type=float, default=0.02, help="mesh voxel size, metres")
    p.add_argument(
        "--trajectory-out", default=None, help="write every tracked frame's pose here (TUM)"
    )
    p.add_argument("--no-loops", action="store_true", help="odometry only, no loop closure")
    p.add_argument("--ready-timeout", type=float, default=60.0, help="seconds to wait")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ngm-slam`` console script."""
    set_process_openmp_threads(TrackingConfig().threads)  # before anything loads OpenMP
    from ngm_service.datasets import open_dataset
    from ngm_service.eval.trajectory import write_tum

    args = _parser().parse_args(argv)
    try:
        dataset = open_dataset(args.spec)
        cfg = SlamConfig(loops=None) if args.no_loops else SlamConfig()
    except (ValueError, FileNotFoundError) as exc:
        print(f"ngm-slam: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"ngm-slam: {exc} (pip install 'neural-graph-map[slam]')", file=sys.stderr)
        return 2
    try:
        with NgmClient.connect(
            args.connect, args.map_id, connect_timeout_s=args.ready_timeout
        ) as ngm:
            ngm.wait_until_ready(
                args.ready_timeout,
                on_warming=lambda s: print(f"ngm-slam: note: {warming_note(s)}", file=sys.stderr),
            )
            stats, stopped = run(ngm, dataset, cfg, args.rate, progress=not args.no_progress)
            if args.mesh_out and stats.keyframes:
                mesh = ngm.mesh(args.voxel_size, timeout_s=600.0)
                mesh.save(args.mesh_out)
                print(f"mesh: {mesh.num_vertices} vertices -> {args.mesh_out}", file=sys.stderr)
    except NgmError as exc:
        print(f"ngm-slam: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if args.trajectory_out:
        write_tum(args.trajectory_out, stats.stamps_s, stats.trajectory_W_C())
    print(json.dumps(stats.summary(), indent=2))
    if stopped:
        print(f"ngm-slam: {stopped}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
