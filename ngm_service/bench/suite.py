"""``ngm-bench suite``: ``ngm-bench live`` over a fixed set of scenes, and the worst of them.

The suite (``SUITE``): Replica office0 re-rendered at 640x360 with GT poses (skipped, with a
note, when ``../shared/data`` is absent: the data never enters the repository); the two-, three-
and four-room apartments at scene and drift seeds 0 and 1 with ``drift-closed`` poses; the
single room with GT poses; every apartment again with Kinect-like depth noise. All synthetic
scenes are 640x360. One service process per scene (``live`` starts and stops it).

Output: one JSON line per scene as it finishes (the ``live`` record, with ``suite_scene``),
then one summary line: ``min_f1_5cm`` / ``min_f1_5cm_settled`` with the scene that gave each,
the TSDF's worst F1, ``scenes``, ``skipped``, ``failed`` and ``wall_s``. Each scene's record is
appended as kind ``live`` and the summary as kind ``live_suite`` unless ``--no-record``.
The whole suite is sized for 30 minutes on 2 cores (``BUDGET_S``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ngm_service.bench.baselines.results import strict_json
from ngm_service.bench.live import live_namespace, record_result, run_live, summary_line

BUDGET_S = 30 * 60.0
"""What the whole suite must fit in on the 2-core CPU (wall seconds)."""
REPLICA_DIR = Path("../shared/data/replica_office0/office0")
_SIZE = "width=640&height=360"


@dataclass(frozen=True)
class SuiteScene:
    """One scene of the suite.

    Attributes:
        name: Short name (``--scenes`` selects by it).
        spec: Dataset spec.
        poses: ``gt`` or ``drift-closed``.
        seed: SLAM drift (and evaluation) seed.
        needs: A path that must exist (shared data), else the scene is skipped.
    """

    name: str
    spec: str
    poses: str
    seed: int = 0
    needs: Path | None = None


def _apartments(noise: bool) -> list[SuiteScene]:
    tag, opt = ("-noise", "&noise=1") if noise else ("", "")
    return [
        SuiteScene(
            f"apartment{rooms}-seed{seed}{tag}",
            f"synthetic:apartment?rooms={rooms}&seed={seed}{opt}&{_SIZE}",
            "drift-closed",
            seed,
        )
        for rooms in (2, 3, 4)
        for seed in (0, 1)
    ]


SUITE: tuple[SuiteScene, ...] = (
    SuiteScene("office0", f"replica:{REPLICA_DIR.as_posix()}?{_SIZE}", "gt", 0, REPLICA_DIR),
    *_apartments(noise=False),
    SuiteScene("room", f"synthetic:room?{_SIZE}", "gt", 0),
    *_apartments(noise=True),
)


def add_suite_parser(sub: Any) -> None:
    """Register ``ngm-bench suite`` on the subcommand parsers."""
    p = sub.add_parser("suite", help="ngm-bench live over the fixed suite; worst F1")
    p.add_argument("--rate", type=float, default=30.0, help="sensor frame rate, Hz")
    p.add_argument("--settle-s", type=float, default=10.0, help="training after each stream, s")
    p.add_argument("--profile", default="cpu", help="settings profile of the service")
    p.add_argument("--config", type=Path, default=None, help="extra settings YAML (service)")
    p.add_argument("--scenes", default=None, help="comma-separated indices or names (default all)")
    p.add_argument("--samples", type=int, default=200_000, help="surface samples per mesh")
    p.add_argument("--json", action="store_true", help="JSON lines (default: one line each)")
    p.add_argument("--results-dir", type=Path, default=None, help="default benchmarks/results")
    p.add_argument("--no-record", action="store_true", help="do not append to the results files")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=main)


def select_scenes(selection: str | None, suite: Sequence[SuiteScene] = SUITE) -> list[SuiteScene]:
    """The scenes named by ``--scenes`` (indices into ``suite`` or names), in suite order.

    Raises:
        ValueError: An index out of range or an unknown name.
    """
    if not selection:
        return list(suite)
    by_name = {s.name: i for i, s in enumerate(suite)}
    picked: set[int] = set()
    for token in (t.strip() for t in selection.split(",")):
        if not token:
            continue
        if token.isdigit() and int(token) < len(suite):
            picked.add(int(token))
        elif token in by_name:
            picked.add(by_name[token])
        else:
            names = ", ".join(by_name)
            raise ValueError(f"--scenes: no scene {token!r} (0-{len(suite) - 1} or {names})")
    return [s for i, s in enumerate(suite) if i in picked]


def summarise(
    records: Sequence[dict[str, Any]],
    skipped: Sequence[dict[str, str]] = (),
    failed: Sequence[dict[str, str]] = (),
    wall_s: float = 0.0,
) -> dict[str, Any]:
    """The summary line: worst end / settled / TSDF F1 with their scenes, counts, wall time."""
    out: dict[str, Any] = {"bench": "live_suite", "scenes": len(records)}
    for key, field in (
        ("min_f1_5cm", lambda r: r.get("end_f1_5cm")),
        ("min_f1_5cm_settled", lambda r: r.get("settled_f1_5cm")),
        ("min_tsdf_f1_5cm", lambda r: (r.get("tsdf") or {}).get("f1_5cm")),
    ):
        scored = [(float(field(r)), r) for r in records if isinstance(field(r), int | float)]
        worst = min(scored, key=lambda p: p[0], default=None)
        out[key] = None if worst is None else worst[0]
        out[f"{key}_scene"] = None if worst is None else _name(worst[1])
    out |= {"skipped": list(skipped), "failed": list(failed), "wall_s": wall_s}
    out["budget_s"] = BUDGET_S
    out["within_budget"] = wall_s <= BUDGET_S
    return out


def _name(rec: dict[str, Any]) -> str:
    return str(rec.get("suite_scene") or rec.get("scene"))


def run_suite(
    scenes: Sequence[SuiteScene],
    options: dict[str, Any],
    emit: Callable[[dict[str, Any]], None],
    runner: Callable[[argparse.Namespace], dict[str, Any]] = run_live,
    results_dir: Path | None = None,
    record: bool = True,
) -> dict[str, Any]:
    """Run ``runner`` (``live``) on every scene, ``emit`` each record, return the summary.

    A scene whose ``needs`` path is missing is skipped; one that raises is listed under
    ``failed`` (with the error) and the suite goes on. Ctrl-C stops the suite.
    """
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    failed: list[dict[str, str]] = []
    for scene in scenes:
        if scene.needs is not None and not scene.needs.exists():
            skipped.append({"scene": scene.name, "reason": f"data absent: {scene.needs}"})
            continue
        args = live_namespace(scene.spec, poses=scene.poses, seed=scene.seed, **options)
        try:
            rec = runner(args)
        except Exception as exc:  # one broken scene must not hide the others' numbers
            traceback.print_exc(file=sys.stderr)
            failed.append({"scene": scene.name, "error": f"{type(exc).__name__}: {exc}"})
            continue
        rec["suite_scene"] = scene.name
        if record:
            record_result(rec, results_dir)
        records.append(rec)
        emit(rec)
    return summarise(records, skipped, failed, time.perf_counter() - t0)


def main(args: argparse.Namespace) -> int:
    """Run ``ngm-bench suite``; exit code 1 when a scene failed."""
    try:
        scenes = select_scenes(args.scenes)
    except ValueError as exc:
        print(f"ngm-bench suite: {exc}", file=sys.stderr)
        return 2
    options = {
        "rate": args.rate,
        "settle_s": args.settle_s,
        "profile": args.profile,
        "config": args.config,
        "samples": args.samples,
        "quiet": args.quiet,
    }

    def emit(rec: dict[str, Any]) -> None:
        print(json.dumps(strict_json(rec)) if args.json else summary_line(rec), flush=True)

    summary = run_suite(
        scenes, options, emit, results_dir=args.results_dir, record=not args.no_record
    )
    if not args.no_record:
        from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

        append_result("live_suite", summary, Path(args.results_dir or DEFAULT_RESULTS_DIR))
    print(json.dumps(strict_json(summary)), flush=True)
    return 1 if summary["failed"] else 0
