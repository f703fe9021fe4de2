"""``ngm-bench scale``: time per frame and memory along a long multi-room sequence, in lockstep.

A keyframe every ``--keyframe-every`` frames of a synthetic apartment loop (four rooms, ``--laps``
times round), each followed by exactly ``--iterations-per-keyframe`` training steps. Per keyframe
the record keeps the wall time of ingest + training (rendering the synthetic frame is data
loading, timed apart), the process RSS, the field bank and keyframe store sizes and the field
count. The first keyframe also waits for the compiled training path and is reported as
``warmup_s``, outside the series. The summary compares the median time per keyframe of the first
and the last quarter of the series (wall and process CPU time, the latter robust to other load on a
shared machine): a ratio near 1 means the cost does not grow with length.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode

from ngm_service.bench.quality import dataset_keyframe

DEFAULT_SCENE = "synthetic:apartment?width=320&height=240"


def add_scale_parser(sub: Any) -> None:
    """Register ``ngm-bench scale`` on the subparsers object ``sub``."""
    p = sub.add_parser("scale", help="time per frame and memory over a long sequence")
    p.add_argument("--scene", default=DEFAULT_SCENE, help="dataset spec (synthetic or real)")
    p.add_argument(
        "--frames", type=int, default=1000, help="frames per lap (synthetic: its frames=)"
    )
    p.add_argument("--laps", type=int, default=1, help="times round the sequence")
    p.add_argument("--profile", default="cpu", help="settings profile")
    p.add_argument("--config", type=Path, default=None, help="extra settings YAML")
    p.add_argument("--keyframe-every", type=int, default=5, help="a keyframe every N frames")
    p.add_argument(
        "--iterations-per-keyframe", type=int, default=3, help="training steps per keyframe"
    )
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this long")
    p.add_argument("--device", default=None, help="auto, cpu or cuda (default: the profile's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the record as one JSON line")
    p.add_argument("--no-record", action="store_true", help="do not append to the results file")
    p.add_argument("--results-dir", type=Path, default=None, help="where <date>-scale.json goes")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=main)


def scene_with_frames(scene: str, frames: int) -> str:
    """``scene`` with ``frames=N`` set when it is a synthetic spec (others are cut later)."""
    if not scene.startswith("synthetic:"):
        return scene
    target, _, query = scene.partition("?")
    options = dict(parse_qsl(query, keep_blank_values=True))
    options["frames"] = str(frames)
    return f"{target}?{urlencode(options)}"


def rss_mb() -> float:
    """Resident set size of this process now, MiB (``/proc/self/statm``; 0 elsewhere)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            pages = int(f.read().split()[1])
    except (OSError, IndexError, ValueError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _quarter_medians(times_s: list[float]) -> tuple[float | None, float | None]:
    q = len(times_s) // 4
    if q < 1:
        return None, None
    return statistics.median(times_s[:q]), statistics.median(times_s[-q:])


def summarise(series: list[dict[str, Any]], keyframe_every: int) -> dict[str, Any]:
    """First- vs last-quarter median time per keyframe, their ratio, memory at both ends."""
    times = [p["frame_s"] for p in series]
    first, last = _quarter_medians(times)
    cpu_first, cpu_last = _quarter_medians([p["cpu_s"] for p in series if "cpu_s" in p])
    out: dict[str, Any] = {
        "keyframes_timed": len(series),
        "first_quarter_median_s": first,
        "last_quarter_median_s": last,
        "last_vs_first_ratio": (last / first) if first and last is not None else None,
        "median_keyframe_s": statistics.median(times) if times else None,
        "ms_per_frame": 1e3 * statistics.median(times) / keyframe_every if times else None,
        # process CPU time does not grow with other load on a shared machine
        "cpu_first_quarter_median_s": cpu_first,
        "cpu_last_quarter_median_s": cpu_last,
        "cpu_last_vs_first_ratio": (cpu_last / cpu_first) if cpu_first and cpu_last else None,
    }
    if series:
        for key in ("rss_mb", "bank_mb", "store_mb", "fields"):
            out[f"{key}_first"], out[f"{key}_last"] = series[0][key], series[-1][key]
    return out


def _step(mapper: Any, kf: Any, iterations: int) -> tuple[float, float, float]:
    """Ingest and training wall seconds, and the process CPU seconds of both."""
    t0, c0 = time.perf_counter(), time.process_time()
    mapper.add_keyframe(kf)
    t1 = time.perf_counter()
    for _ in range(iterations):
        mapper.train_step()
    return t1 - t0, time.perf_counter() - t1, time.process_time() - c0


def run_scale(args: argparse.Namespace) -> dict[str, Any]:
    """Run the sequence described by parsed ``ngm-bench scale`` arguments; return the record."""
    from ngm_service.bench.speed import setup_profile
    from ngm_service.datasets import open_dataset
    from ngm_service.engine.mapper import Mapper

    if args.frames < 1 or args.laps < 1 or args.keyframe_every < 1:
        raise SystemExit("--frames, --laps and --keyframe-every must be >= 1")
    if args.iterations_per_keyframe < 0:
        raise SystemExit("--iterations-per-keyframe must be >= 0")
    settings, device = setup_profile(args.profile, args.config, args.device, args.seed)
    scene = scene_with_frames(args.scene, args.frames)
    ds = open_dataset(scene)
    n = min(len(ds), args.frames)
    frames = [lap * n + i for lap in range(args.laps) for i in range(0, n, args.keyframe_every)]
    mapper = Mapper.from_settings(settings, device)
    deadline = None if args.max_minutes is None else time.perf_counter() + 60 * args.max_minutes
    series: list[dict[str, Any]] = []
    warmup_s, data_s, truncated = 0.0, 0.0, False
    t_start = time.perf_counter()
    for j, g in enumerate(frames):
        if deadline is not None and time.perf_counter() > deadline:
            truncated = True
            break
        t0 = time.perf_counter()
        frame = ds[g % n]  # laps repeat frames: the timestamp follows the keyframe count
        kf = dataset_keyframe(frame, g, frame.T_W_C, timestamp_s=g / 30.0)
        data_s += time.perf_counter() - t0
        ingest_s, train_s, cpu_s = _step(mapper, kf, args.iterations_per_keyframe)
        if j == 0:  # compiles of the training shape run in the background: wait, keep apart
            t1 = time.perf_counter()
            mapper.bank.encoding.wait_compiled()
            warmup_s = ingest_s + train_s + time.perf_counter() - t1
            continue
        st = mapper.status()
        series.append(
            {
                "keyframe": j,
                "frame": g,
                "frame_s": ingest_s + train_s,
                "ingest_s": ingest_s,
                "train_s": train_s,
                "cpu_s": cpu_s,
                "rss_mb": rss_mb(),
                "bank_mb": st.field_bank_mb,
                "store_mb": st.keyframe_store_mb,
                "fields": st.fields,
            }
        )
        if not args.quiet and (j % 20 == 0 or j == len(frames) - 1):
            p = series[-1]
            print(
                f"scale: keyframe {j}/{len(frames)} frame {g} {p['frame_s']:.2f} s "
                f"fields={p['fields']} rss={p['rss_mb']:.0f} MiB",
                file=sys.stderr,
                flush=True,
            )
    return {
        "bench": "scale",
        "scene": scene,
        "profile": args.profile,
        "device": str(device),
        "frames_per_lap": n,
        "laps": args.laps,
        "keyframe_every": args.keyframe_every,
        "iterations_per_keyframe": args.iterations_per_keyframe,
        "keyframes": mapper.status().keyframes,
        "truncated": truncated,
        "warmup_s": warmup_s,
        "data_s": data_s,
        "wall_s": time.perf_counter() - t_start,
        "summary": summarise(series, args.keyframe_every),
        "series": series,
    }


def main(args: argparse.Namespace) -> int:
    """``ngm-bench scale``: run, append to ``<date>-scale.json``, print JSON."""
    from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

    record = run_scale(args)
    if not args.no_record:
        path = append_result("scale", record, Path(args.results_dir or DEFAULT_RESULTS_DIR))
        print(f"scale: appended to {path}", file=sys.stderr)
    print(json.dumps(record) if args.json else json.dumps(record, indent=1))
    return 0
