"""``ngm-replay``: stream a dataset and its simulated SLAM events through ``ngm_client``.

This is the reference integration of a SLAM front-end: keyframes go out with their current
(drifted) pose and are acknowledged, pose-graph updates restate keyframe poses, and every frame's
tracking pose is published best effort.

Example:
    >>> from ngm_client import NgmClient
    >>> from ngm_service.datasets import open_dataset, simulate_slam
    >>> timeline = simulate_slam(open_dataset("synthetic:room?frames=60"))   # doctest: +SKIP
    >>> with NgmClient.connect("tcp/127.0.0.1:7447") as ngm:                  # doctest: +SKIP
    ...     stats = replay_timeline(ngm, timeline)
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ngm_client import NgmClient, NgmError, warming_note
from ngm_frontends.read_ahead import ReadAhead

logger = logging.getLogger(__name__)

_EDGE_KINDS = {"odom": "odometry", "loop": "loop", "covis": "covisibility"}


@dataclass
class ReplayStats:
    """What a replay sent and how long the acknowledgements took.

    Attributes:
        keyframes: Keyframes acknowledged.
        duplicates: Of those, acknowledged as already stored.
        graph_updates: Graph updates acknowledged.
        frames: Frame poses published.
        ack_ms: Round trip of every keyframe acknowledgement, milliseconds.
        wall_s: Duration of the replay.
        first_ack_unix_s: Wall-clock time (``time.time()``) of the first keyframe
            acknowledgement (None before it), to time a service's start to its first ack.
    """

    keyframes: int = 0
    duplicates: int = 0
    graph_updates: int = 0
    frames: int = 0
    ack_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    first_ack_unix_s: float | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (ack latency p50 / p99)."""
        acks = np.asarray(self.ack_ms) if self.ack_ms else np.zeros(1)
        return {
            "keyframes": self.keyframes,
            "duplicates": self.duplicates,
            "graph_updates": self.graph_updates,
            "frames": self.frames,
            "ack_ms_p50": float(np.percentile(acks, 50)),
            "ack_ms_p99": float(np.percentile(acks, 99)),
            "wall_s": self.wall_s,
            "first_ack_unix_s": self.first_ack_unix_s,
        }


def replay_timeline(
    client: NgmClient,
    timeline: Any,
    *,
    rate_hz: float | None = None,
    progress: bool = True,
    before_graph_update: Callable[[Any], None] | None = None,
) -> ReplayStats:
    """Send every event of a SLAM timeline through the client, in order.

    Args:
        client: A connected client (``wait_until_ready`` already called).
        timeline: ``ngm_service.datasets.Timeline`` (keyframe, graph-update and frame events),
            or any sized iterable of them (e.g. a ``ReadAhead`` of one).
        rate_hz: Pace frame events at this rate (None: as fast as acknowledgements allow).
        progress: Show a tqdm progress bar on stderr.
        before_graph_update: Called with each graph-update event before it is sent (e.g. to
            snapshot the mesh before a loop closure).

    Returns:
        Counters and acknowledgement latencies.
    """
    from tqdm import tqdm

    stats = ReplayStats()
    t_start = time.perf_counter()
    period = None if not rate_hz else 1.0 / rate_hz
    bar = tqdm(
        total=len(timeline),
        unit="ev",
        disable=not progress,
        file=sys.stderr,
        desc="replay",
        dynamic_ncols=True,
    )
    with bar:
        for event in timeline:
            kind = type(event).__name__
            if kind == "KeyframeEvent":
                _send_keyframe(client, event, stats)
            elif kind == "GraphUpdateEvent":
                if before_graph_update is not None:
                    before_graph_update(event)
                _send_graph(client, event)
                stats.graph_updates += 1
            elif kind == "FrameEvent":
                _send_frame(client, event, stats)
                if period is not None:
                    _pace(t_start, stats.frames * period)
            bar.update(1)
            bar.set_postfix(kf=stats.keyframes, graph=stats.graph_updates, refresh=False)
    stats.wall_s = time.perf_counter() - t_start
    return stats


def _send_keyframe(client: NgmClient, event: Any, stats: ReplayStats) -> None:
    frame = event.frame
    t0 = time.perf_counter()
    ack = client.add_keyframe(
        event.keyframe_id,
        frame.rgb,
        frame.depth_m,
        frame.intrinsics,
        frame.T_W_C,
        timestamp_s=float(frame.timestamp_s),
    )
    stats.ack_ms.append((time.perf_counter() - t0) * 1e3)
    if stats.first_ack_unix_s is None:
        stats.first_ack_unix_s = time.time()
    stats.keyframes += 1
    stats.duplicates += int(ack.duplicate)


def _send_graph(client: NgmClient, event: Any) -> None:
    edges = [(int(a), int(b), _EDGE_KINDS.get(k, "odometry")) for a, b, k in event.edges]
    client.update_graph(event.seq, event.poses, removed=event.removed, edges=edges)


def _send_frame(client: NgmClient, event: Any, stats: ReplayStats) -> None:
    if not np.isfinite(event.T_W_C).all():  # tracking lost: nothing to publish
        return
    client.send_frame_pose(
        event.T_W_C, frame_index=int(event.frame_index), timestamp_s=float(event.timestamp_s)
    )
    stats.frames += 1


def _pace(t_start: float, due_s: float) -> None:
    delay = t_start + due_s - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def _parser() -> argparse.ArgumentParser:
    from ngm_service.datasets.slam_sim import FRONTEND_KEYFRAME_ROT_DEG, FRONTEND_KEYFRAME_TRANS_M

    p = argparse.ArgumentParser(
        prog="ngm-replay",
        description="Stream a dataset with simulated SLAM events (keyframes, drift, loop "
        "closure) to an NGM service.",
    )
    p.add_argument("spec", help="dataset spec, e.g. synthetic:room?frames=120 or replica:PATH")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="Zenoh router endpoint")
    p.add_argument("--map-id", default="default")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="reproducible run: no pacing, each ack is awaited (start the service "
        "with --mode lockstep so that acks wait for the keyframe's training)",
    )
    p.add_argument("--rate", type=float, default=None, help="frame rate to pace at, Hz")
    p.add_argument("--mesh-out", default=None, help="write the final mesh (PLY) here")
    p.add_argument("--voxel-size", type=float, default=0.02, help="mesh voxel size, metres")
    p.add_argument("--keyframe-every", type=int, default=10, help="a keyframe every N frames")
    p.add_argument(
        "--keyframe-trans",
        type=float,
        default=FRONTEND_KEYFRAME_TRANS_M,
        help="also a keyframe once the camera moved this far since the last one, m (0: off)",
    )
    p.add_argument(
        "--keyframe-rot",
        type=float,
        default=FRONTEND_KEYFRAME_ROT_DEG,
        help="also a keyframe once the camera turned this much, degrees (0: off)",
    )
    p.add_argument("--drift-trans", type=float, default=0.02, help="metres per metre")
    p.add_argument("--drift-yaw", type=float, default=None, help="degrees per metre")
    p.add_argument("--correction", choices=["gt", "pgo"], default="gt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ready-timeout", type=float, default=60.0, help="seconds to wait")
    p.add_argument("--no-progress", action="store_true")
    return p


def _timeline(args: argparse.Namespace) -> Any:
    from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam

    kw: dict[str, Any] = {
        "keyframe_every": args.keyframe_every,
        "keyframe_trans_m": args.keyframe_trans or None,
        "keyframe_rot_deg": args.keyframe_rot or None,
        "seed": args.seed,
        "drift_trans_m_per_m": args.drift_trans,
        "correction": args.correction,
    }
    if args.drift_yaw is not None:
        kw["drift_yaw_deg_per_m"] = args.drift_yaw
    return simulate_slam(open_dataset(args.spec), SlamSimConfig(**kw))


def _print_warming(status: Any) -> None:
    print(f"ngm-replay: note: {warming_note(status)}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ngm-replay`` console script."""
    import json

    args = _parser().parse_args(argv)
    try:
        timeline = _timeline(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"ngm-replay: {exc}", file=sys.stderr)
        return 2
    events = ReadAhead(timeline).start()  # the first images load while the service starts
    try:
        with NgmClient.connect(
            args.connect, args.map_id, connect_timeout_s=args.ready_timeout
        ) as ngm:
            status = ngm.wait_until_ready(args.ready_timeout, on_warming=_print_warming)
            if args.lockstep and status.mode != "lockstep":
                print(f"ngm-replay: note: the service runs in {status.mode} mode", file=sys.stderr)
            stats = replay_timeline(
                ngm,
                events,
                rate_hz=None if args.lockstep else args.rate,
                progress=not args.no_progress,
            )
            if args.mesh_out:
                mesh = ngm.mesh(args.voxel_size, timeout_s=600.0)
                mesh.save(args.mesh_out)
                print(f"mesh: {mesh.num_vertices} vertices -> {args.mesh_out}", file=sys.stderr)
    except NgmError as exc:
        print(f"ngm-replay: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        events.close()
    print(json.dumps(stats.summary(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
