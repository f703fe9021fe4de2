"""``ngm-bench first-start``: what a new user meets, from ``serve`` to the first ack.

Each run starts ``ngm-service serve`` and ``ngm-replay SPEC`` at its defaults at the same
moment, as a user does after the demo, and measures from the start of ``serve``:

- ``first_ack_s``: the first keyframe acknowledged (the replay's ``first_ack_unix_s``);
- ``full_speed_s``: status no longer ``warming`` (the kernels compiled);
- the exit: SIGINT after that, exit code 0 and nothing printed after ``bye``;
- with ``--stop-cycles N``: N more starts stopped by SIGINT / SIGTERM while torch compiles,
  half idle, half training, and how many exited cleanly.

A *cold* run has empty kernel caches and an empty temp folder (``NGM_CACHE_DIR`` and
``TMPDIR`` on fresh folders, ``NUMBA_CACHE_DIR``, ``TORCHINDUCTOR_CACHE_DIR`` and
``TRITON_CACHE_DIR`` unset): a new machine, container or CI runner. The *warm* run after it
reuses that cache with a new temp folder: a restart. Records go to
``benchmarks/results/<date>-first_start.json`` unless ``--no-record``.

Example:
    ngm-bench first-start --runs 3 --stop-cycles 50 --json
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_SCENE = "synthetic:room?frames=60"
CACHE_VARIABLES = ("NUMBA_CACHE_DIR", "TORCHINDUCTOR_CACHE_DIR", "TRITON_CACHE_DIR")


def fresh_env(root: Path, cache: Path | None = None) -> dict[str, str | None]:
    """Environment changes of a run under ``root``: kernel cache ``cache`` (default a new
    ``root/cache``), temp folder ``root/tmp``, the libraries' own cache variables unset."""
    tmp = root / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    env: dict[str, str | None] = {v: None for v in CACHE_VARIABLES}
    env.update(NGM_CACHE_DIR=str(cache or root / "cache"), TMPDIR=str(tmp))
    return env


def start_replay(endpoint: str, spec: str, env: dict[str, str | None], out: Path) -> Any:
    """``ngm-replay SPEC --connect ENDPOINT`` at its defaults (no progress bar), stdout to
    ``out``/replay.json and stderr to ``out``/replay.err."""
    from ngm_service.transport.service_process import child_env

    cmd = [sys.executable, "-m", "ngm_frontends.replay", spec, "--connect", endpoint]
    with (out / "replay.json").open("wb") as o, (out / "replay.err").open("wb") as e:
        return subprocess.Popen(
            [*cmd, "--no-progress"], stdout=o, stderr=e, stdin=subprocess.DEVNULL,
            env=child_env(env),
        )  # fmt: skip


def one_start(
    spec: str,
    env: dict[str, str | None],
    out: Path,
    profile: str = "cpu",
    full_speed_timeout_s: float = 600.0,
    replay_timeout_s: float = 300.0,
) -> dict[str, Any]:
    """Start ``serve`` and ``ngm-replay`` together, time the first ack and full speed, stop.

    Args:
        full_speed_timeout_s: Longest wait for full speed after the replay (0: stop at once).
        replay_timeout_s: Longest wait for the replay.

    Returns:
        ``replay_rc``, ``replay_stderr``, ``first_ack_s``, ``full_speed_s`` (None if still
        warming then), ``keyframes`` (acknowledged), ``stored`` (in the service's store) and
        ``stored_s`` (seconds after the replay until all were), ``warming_after_replay``,
        ``exit_code``, ``after_bye``, ``clean_exit``.
    """
    from ngm_service.transport.service_process import ServiceProcess

    svc = ServiceProcess(profile, None, prefix="ngm-first-", env=env)
    t0 = time.time()
    svc.start()
    replay = start_replay(svc.endpoint, spec, env, out)
    try:
        replay_rc = replay.wait(replay_timeout_s)
        summary = _summary(out / "replay.json")
        after = _after_replay(svc, int(summary.get("keyframes") or 0), full_speed_timeout_s)
    finally:
        if replay.poll() is None:
            replay.kill()
        svc.stop()
    first = summary.get("first_ack_unix_s")
    full_speed = after["full_speed_at"]
    return {
        "replay_rc": replay_rc,
        "replay_stderr": (out / "replay.err").read_text(errors="replace").strip()[-2000:],
        "first_ack_s": None if first is None else round(first - t0, 3),
        "full_speed_s": None if full_speed is None else round(full_speed - t0, 2),
        "keyframes": summary.get("keyframes"),
        "stored": after["stored"],
        "stored_s": after["stored_s"],
        "status_timeouts": after["status_timeouts"],
        "warming_after_replay": after["warming"],
        "exit_code": svc.exit_code,
        "after_bye": svc.after_bye,
        "clean_exit": svc.exit_code == 0 and svc.after_bye == "",
    }


def _summary(path: Path) -> dict[str, Any]:
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return {}


def _after_replay(svc: Any, acked: int, full_speed_timeout_s: float) -> dict[str, Any]:
    """Once the replay ended: whether the service still warms, how long until every acked
    keyframe is in its store (``stored``, ``stored_s``: at most 120 s), then the wall-clock time
    at which status first says not warming (None: not within ``full_speed_timeout_s``), and
    how many status requests timed out on the busy worker (``status_timeouts``)."""
    from ngm_client import NgmClient, NgmError, NgmTimeout

    t0 = time.time()
    busy = [0]

    def status_within(deadline: float) -> Any:
        # status waits its turn on the engine's worker, which a fresh service shares with
        # its first compiled steps: on an oversubscribed machine one may time out (TIMEOUT,
        # measured under a second workload); ask again, and count it
        while True:
            try:
                return ngm.status(timeout_s=30.0)
            except NgmTimeout:
                busy[0] += 1
                if time.time() >= deadline:
                    raise

    with NgmClient.connect(svc.endpoint, connect_timeout_s=30.0) as ngm:
        status = status_within(t0 + 120.0)
        out = {"warming": status.warming, "full_speed_at": None}
        while status.keyframes < acked and time.time() < t0 + 120.0:
            time.sleep(0.25)
            status = status_within(t0 + 120.0)
        out.update(stored=status.keyframes, stored_s=round(time.time() - t0, 2))
        deadline = time.time() + full_speed_timeout_s
        while status.warming and time.time() < deadline:
            time.sleep(0.25)
            try:
                status = ngm.status(timeout_s=5.0)
            except NgmError:
                continue  # busy for a moment: ask again
        if not status.warming:
            out["full_speed_at"] = time.time()
    out["status_timeouts"] = busy[0]
    return out


STOP_SETTINGS = {
    "device": "cpu",
    "training": {"fields_per_step": 2, "rays_per_field": 64},
    "engine": {"status_interval_s": 60.0},
}
"""Settings of the stop cycles: the cpu profile with torch.compile on (the background compiles
are what a stop meets) and a small training step."""


def stop_cycles(
    n: int, root: Path, training: bool, seed: int = 0, workers: int = 1, idle_max_s: float = 3.0
) -> list[dict[str, Any]]:
    """``n`` starts of ``serve``, each stopped by SIGINT or SIGTERM in turn while torch still
    compiles (an empty inductor cache per cycle), after a random 0 to ``idle_max_s`` idle
    (with ``training``: once three keyframes are in and it has trained), ``workers`` services
    at a time.

    Returns:
        Per cycle: ``signal``, ``exit_code``, ``after_bye`` ("" when clean), ``warming`` (at
        the stop), ``clean``, and for an unclean one its log's ``log_tail``.
    """
    import random
    from concurrent.futures import ThreadPoolExecutor

    rng = random.Random(seed)
    frames = _tiny_frames() if training else []
    idle = [rng.uniform(0.0, idle_max_s) for _ in range(n)]
    with ThreadPoolExecutor(max(1, workers)) as pool:
        return list(pool.map(lambda i: _one_stop(i, root, frames, idle[i]), range(n)))


def _one_stop(i: int, root: Path, frames: list[Any], idle_s: float) -> dict[str, Any]:
    import signal

    from ngm_service.transport.service_process import ServiceProcess

    sig = (signal.SIGINT, signal.SIGTERM)[i % 2]
    env: dict[str, str | None] = {"TORCHINDUCTOR_CACHE_DIR": str(root / f"inductor-{i}")}
    svc = ServiceProcess(config=STOP_SETTINGS, prefix="ngm-stop-", env=env)
    svc.start()
    try:
        ngm, _ = svc.connect(full_speed=False)
        with ngm:
            for k, frame in enumerate(frames):
                ngm.add_keyframe(k, frame.rgb, frame.depth_m, frame.intrinsics, frame.T_W_C)
            _until(lambda: not frames or ngm.status().iterations > 0, 120.0)
            time.sleep(idle_s)
            warming = ngm.status().warming
    finally:
        svc.stop(sig=sig)
    clean = svc.exit_code == 0 and svc.after_bye == ""
    return {
        "signal": int(sig),
        "exit_code": svc.exit_code,
        "after_bye": svc.after_bye,
        "warming": warming,
        "clean": clean,
        **({} if clean else {"log_tail": svc.tail(25)}),
    }


def _tiny_frames() -> list[Any]:
    from ngm_service.datasets import open_dataset

    ds = open_dataset("synthetic:room?frames=3&width=64&height=48")
    return [ds[i] for i in range(len(ds))]


def _until(done: Any, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"not done within {timeout_s:.0f} s")
        time.sleep(0.1)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """``--runs`` pairs of a cold and a warm start; the record with medians."""
    log = None if args.quiet else (lambda m: print(f"first-start: {m}", file=sys.stderr))
    runs: dict[str, list[dict[str, Any]]] = {"cold": [], "warm": []}
    for i in range(args.runs):
        root = Path(tempfile.mkdtemp(prefix="ngm-first-start-"))
        try:
            for kind in ("cold", "warm"):
                out = root / kind
                out.mkdir()
                env = fresh_env(out, cache=root / "cache")
                result = one_start(args.scene, env, out, args.profile, args.full_speed_timeout)
                runs[kind].append(result)
                if log:
                    log(f"run {i + 1} {kind}: {_line(result)}")
        finally:
            shutil.rmtree(root, ignore_errors=True)
    record = {"bench": "first_start", "scene": args.scene, "profile": args.profile}
    record.update(_medians(runs))
    if args.stop_cycles:
        record["stop_cycles"] = _stop_cycles(args.stop_cycles, log)
    return record


def _stop_cycles(n: int, log: Any) -> dict[str, Any]:
    root = Path(tempfile.mkdtemp(prefix="ngm-stop-cycles-"))
    try:
        idle = stop_cycles(n - n // 2, root / "idle", training=False)
        busy = stop_cycles(n // 2, root / "training", training=True, seed=1)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    out = {
        "cycles": n,
        "clean_idle": sum(r["clean"] for r in idle),
        "clean_training": sum(r["clean"] for r in busy),
        "warming_at_stop": sum(r["warming"] for r in idle + busy),
        "unclean": [r for r in idle + busy if not r["clean"]],
    }
    if log:
        log(f"stop cycles: {out['clean_idle'] + out['clean_training']} of {n} clean")
    return out


def _line(r: dict[str, Any]) -> str:
    return (
        f"replay rc {r['replay_rc']}, first ack {r['first_ack_s']} s, full speed "
        f"{r['full_speed_s']} s, exit {r['exit_code']}{'' if r['clean_exit'] else ' (unclean)'}"
    )


def _medians(runs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    out: dict[str, Any] = {"runs": runs}
    for kind, results in runs.items():
        for key in ("first_ack_s", "full_speed_s"):
            values = [r[key] for r in results if r[key] is not None]
            out[f"{kind}_{key}_median"] = statistics.median(values) if values else None
            out[f"{kind}_{key}_max"] = max(values) if values else None
        out[f"{kind}_replays_ok"] = sum(r["replay_rc"] == 0 for r in results)
    every = [r for results in runs.values() for r in results]
    out["clean_exits"] = sum(r["clean_exit"] for r in every)
    out["starts"] = len(every)
    return out


def add_first_start_parser(sub: Any) -> None:
    """Register ``ngm-bench first-start``."""
    p = sub.add_parser("first-start", help="serve + ngm-replay from empty and kept caches")
    p.add_argument("--runs", type=int, default=3, help="pairs of a cold and a warm start")
    p.add_argument("--scene", default=DEFAULT_SCENE, help="dataset spec the replay streams")
    p.add_argument("--profile", default="cpu")
    p.add_argument(
        "--full-speed-timeout", type=float, default=600.0, help="longest wait for full speed, s"
    )
    p.add_argument(
        "--stop-cycles",
        type=int,
        default=0,
        help="also start and stop serve this many times (half idle, half training) and count "
        "the clean exits",
    )
    p.add_argument("--json", action="store_true", help="print the record as one JSON object")
    p.add_argument("--no-record", action="store_true", help="do not append to benchmarks/results")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=main)


def main(args: argparse.Namespace) -> int:
    """Run, record, print; 1 when a replay failed or an exit was not clean."""
    from ngm_service.bench.baselines.results import append_result

    record = run(args)
    if not args.no_record:
        record["results_file"] = str(append_result("first_start", record))
    keys = [k for k in record if k.endswith(("_median", "_max", "_ok")) or k in ("clean_exits",)]
    print(json.dumps(record) if args.json else "  ".join(f"{k}={record[k]}" for k in keys))
    every = record["runs"]["cold"] + record["runs"]["warm"]
    cycles_ok = not record.get("stop_cycles", {}).get("unclean")
    return 0 if cycles_ok and all(r["replay_rc"] == 0 and r["clean_exit"] for r in every) else 1
